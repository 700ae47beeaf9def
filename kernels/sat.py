"""Saturated pixels for the bound pass and the generated variants' backward (Warp).

``mark_saturated`` marks the pixels whose log-sum (or an upper bound on it) is below ln(eps);
``sat_rows`` and ``sat_cols`` build the summed-area tables of the unsaturated pixels, so a
scatter skips a face whose grown box holds none in O(1) (``soft.face_box``); ``trans_start``
starts the production forward's accumulators with those marks. Tables as in
:class:`common.ViewLayout`.
"""

import warp as wp

from .common import ViewLayout, family


@wp.kernel(enable_backward=False)
def sat_rows(sat: wp.array(dtype=wp.int32), views: ViewLayout, satsum: wp.array(dtype=wp.int32)):
    """Row prefix sums of unsaturated pixels (launch: views x max height)."""
    k, j = wp.tid()
    w = views.w[k]
    if j >= views.h[k]:
        return
    base = views.sat_off[k] + (j + 1) * (w + 1)
    run = int(0)
    for i in range(w):
        run += 1 - sat[views.off[k] + j * w + i]
        satsum[base + i + 1] = run


@wp.kernel(enable_backward=False)
def sat_cols(views: ViewLayout, satsum: wp.array(dtype=wp.int32)):
    """Column prefix sums over the row sums (launch: views x max width)."""
    k, i = wp.tid()
    w = views.w[k]
    if i >= w:
        return
    for j in range(1, views.h[k]):
        a = views.sat_off[k] + (j + 1) * (w + 1) + i + 1
        satsum[a] = satsum[a] + satsum[a - (w + 1)]


def _marks(scalar) -> dict:
    """Marking saturated pixels, and the production accumulators' start after a bound pass."""

    @wp.kernel(enable_backward=False)
    def mark_saturated(
        bound: wp.array(dtype=scalar), log_eps: scalar, sat: wp.array(dtype=wp.int32)
    ):
        """sat |= (bound < ln eps): bound is an upper bound on logsum (or logsum itself)."""
        p = wp.tid()
        if bound[p] < log_eps:
            sat[p] = 1

    @wp.kernel(enable_backward=False)
    def trans_start(sat: wp.array(dtype=wp.int32), one: scalar, marked: scalar,
                    acc: wp.array(dtype=scalar)):
        """The default forward's starting values after a bound pass (launch: pixels): ``one``
        (the empty product 1, or the empty log-sum 0), but ``marked`` (0, or -1e30) where the
        pass marked the pixel saturated, so ``alpha_rec`` / ``alpha_log`` give it A = 1 (and
        "product"'s ``scatter_rec`` skips it; without a bound pass acc is filled with
        ``one``)."""
        p = wp.tid()
        v = one
        if sat[p] != 0:
            v = marked
        acc[p] = v

    return dict(mark_saturated=mark_saturated, trans_start=trans_start, sat_rows=sat_rows,
                sat_cols=sat_cols)


kernels = family(_marks)
