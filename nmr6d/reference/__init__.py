"""Plain numpy reference rasterisers (float64): the ground truth for the Warp kernels.

Everything here is dense and deliberately simple: every pixel is tested against every face (in
memory-bounded chunks), in float64, with the formulas below written out once. The Warp kernels in
``kernels/`` implement exactly the same formulas; tests compare them with this module.

Conventions (see :mod:`nmr6d.geometry`)
---------------------------------------
* Camera frame: OpenCV, x right, y down, z forward; metres and radians.
* Pose: model vertices ``v`` (pose frame, metres) map to the camera frame as ``P = R @ v + t``
  with ``R = so3_exp(omega) @ R0`` (left so(3) increment ``omega`` in radians on a base rotation
  ``R0``) and ``t`` in metres.
* Image coordinates (u, v) in pixels, origin at the top-left *corner* of the image; pixel
  (column i, row j) has its centre at (i + 0.5, j + 0.5). Images are arrays of shape (H, W)
  indexed ``[row j, column i]``.

Formulas
--------
1. Projection: ``u = fx * P_x / P_z + cx``, ``v = fy * P_y / P_z + cy``, depth ``z = P_z``.
2. A face is *active* iff all three vertex depths are ``> znear`` and its doubled screen area
   ``|cross(p1 - p0, p2 - p0)| > area_eps`` (px^2). Inactive faces contribute nothing: triangles
   that cross the near plane are dropped (not clipped); degenerate faces are dropped.
3. Soft silhouette (SoftRas), for a pixel centre p and an active face f with edges
   ``a_k -> b_k`` = (p0 -> p1, p1 -> p2, p2 -> p0):
   ``d2 = min_k |p - a_k - s_k (b_k - a_k)|^2`` with
   ``s_k = clip(dot(p - a_k, b_k - a_k) / |b_k - a_k|^2, 0, 1)``; p is inside iff the edge
   functions ``e_k = cross(b_k - a_k, p - a_k)`` are all ``>= 0`` or all ``<= 0`` (no back-face
   culling); ``x = +d2 / sigma`` inside, ``-d2 / sigma`` outside; ``D = sigmoid(x)``. An outside
   pair with ``d2 > r2 = sigma * ln((1 - eps) / eps)`` is dropped (there ``D < eps``); inside pairs
   always count. ``logsum(p) = sum_f log(1 - D_f) = -sum_f softplus(x_f)`` and
   ``A(p) = 1 - exp(logsum(p))``.
4. Soft IoU with a target mask M in [0, 1] and weights w >= 0: ``inter = sum w A M``,
   ``union = sum w (A + M - A M)``, ``IoU = inter / union`` (0 when ``union == 0``).
5. Hard z-buffer over several instances: pixel centre p is covered by active face f iff inside
   (rule above); with screen barycentrics ``l_k`` the perspective-correct depth is
   ``1 / z_p = sum_k l_k / z_k``; each pixel keeps the smallest depth, ties going to the smaller
   global face index (faces numbered instance by instance, in input order).

Notes on the soft formula
-------------------------
* Along an edge shared by two coplanar faces of one layer, both faces see ``d2 = 0`` (D = 1/2),
  so A dips to ``1 - 1/4 = 0.75`` exactly on the edge (``1 - 2^-k`` at a vertex shared by k
  faces); other layers covering the pixel fill the dip in.
* On an outer contour where L faces meet (e.g. the front and the back face of a closed mesh),
  A = ``1 - 2^-L`` on the contour itself, so the 0.5 level lies outside the geometric contour
  (about 0.66 px outside for L = 2 and sigma = 0.5).
* A has jumps of about ``eps * (1 - A)`` where a pair crosses the cut-off radius, and jumps when
  a face changes activity (near-plane crossing, area through ``area_eps``); the gradients below
  are those of the smooth pieces.

Modules
-------
``common`` (default parameters, input checks, active faces, pixel centres), ``pose`` (projection,
the Rodrigues derivative, the chain rule to a pose), ``soft`` (formulas 3-4 and their gradients)
and ``hard`` (formula 5); everything public is imported here.
"""

from nmr6d.reference.common import (
    DEFAULT_AREA_EPS,
    DEFAULT_EPS,
    DEFAULT_SIGMA,
    DEFAULT_ZNEAR,
    active_faces_ref,
)
from nmr6d.reference.hard import hard_raster_ref
from nmr6d.reference.pose import project_ref, so3_exp_derivative
from nmr6d.reference.soft import (
    cutoff_r2,
    loss_and_grad_ref,
    render_soft_ref,
    render_soft_ref_vjp,
    soft_iou_ref,
    soft_iou_ref_grad,
    soft_silhouette_ref,
    soft_silhouette_ref_vjp,
)

__all__ = [
    "DEFAULT_AREA_EPS",
    "DEFAULT_EPS",
    "DEFAULT_SIGMA",
    "DEFAULT_ZNEAR",
    "active_faces_ref",
    "cutoff_r2",
    "hard_raster_ref",
    "loss_and_grad_ref",
    "project_ref",
    "render_soft_ref",
    "render_soft_ref_vjp",
    "so3_exp_derivative",
    "soft_iou_ref",
    "soft_iou_ref_grad",
    "soft_silhouette_ref",
    "soft_silhouette_ref_vjp",
]
