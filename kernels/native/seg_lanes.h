// seg_lanes: the default scatter's per-lane-group distances and factors (kernels/lanes.py).
// Read by kernels/lanes.py at import and pasted into a wp.func_native body (no include guard:
// it is a function body, not a declaration). At import, kernels/lanes.py replaces two
// placeholders: the lane count, and the exp line by exp_neg_f32.h or exp_neg_f64.h (so this
// comment names neither). clang's vector extensions on the
// CPU; CUDA, and a build with NMR6D_SCALAR_SEG defined, take the plain loop at the end.
// Relies on Warp's internal layout of its types: wp::mat_t<R, C, T>::data[R][C] and
// wp::vec_t<N, T>::c[N] (checked by tests/test_kernels.py on every Warp version in the range
// pyproject states; NMR6D_NO_NATIVE=1 replaces it by a pure-Warp function).
typedef decltype(py) T;
wp::mat_t<5, LANE_COUNT, T> r;
#if defined(__clang__) && !defined(__CUDA_ARCH__) && !defined(NMR6D_SCALAR_SEG)
typedef T V __attribute__((ext_vector_type(LANE_COUNT)));
V lane;
for (int l = 0; l < LANE_COUNT; ++l) lane[l] = T(l);
const V zero = (V)T(0);
const V one = (V)T(1);
V hm, dm;
typedef decltype(hm < hm) M;
M k;
#define NMR6D_EDGE(A, K)                                                           \
    {                                                                              \
        const T wx = x0 - A.c[0], wy = py - A.c[1];                                \
        const T ux = fr.data[K][0], uy = fr.data[K][1];                            \
        const T nx = fr.data[K][2], ny = fr.data[K][3];                            \
        const V s = lane * ux + (wx * ux + wy * uy);                               \
        const V h = lane * nx + (wx * nx + wy * ny);                               \
        const V ex = s - __builtin_elementwise_min(__builtin_elementwise_max(s, zero), \
                                                   (V)fr.data[K][4]);              \
        const V d = h * h + ex * ex;                                               \
        if (K == 0) {                                                              \
            hm = h;                                                                \
            dm = d;                                                                \
            k = k ^ k;                                                             \
        } else {                                                                   \
            const M m = d < dm; /* strict: the first nearest edge */               \
            k = (m & K) | (~m & k);                                                \
            hm = __builtin_elementwise_min(hm, h);                                 \
            dm = __builtin_elementwise_min(dm, d);                                 \
        }                                                                          \
    }
NMR6D_EDGE(p0, 0)
NMR6D_EDGE(p1, 1)
NMR6D_EDGE(p2, 2)
#undef NMR6D_EDGE
// y = exp(-x), x = d2 / sigma capped at 80 (no denormals)
const V x = __builtin_elementwise_min(dm * inv_sigma, (V)T(80));
V y;
EXP_NEG_LANES
const V sg = one / (one + y);  // sigmoid(x)
const M ins = hm >= zero;
// inside: 1 - D = 1 - sigmoid(x) = y sigmoid(x), v = sigmoid(x);
// outside: 1 - D = sigmoid(x), v = sigmoid(x) - 1 (bitwise selects: exact)
const V f = __builtin_bit_cast(V, (ins & __builtin_bit_cast(M, y * sg))
                                      | (~ins & __builtin_bit_cast(M, sg)));
const V v = __builtin_bit_cast(V, (ins & __builtin_bit_cast(M, sg))
                                      | (~ins & __builtin_bit_cast(M, sg - one)));
const V kf = __builtin_convertvector(k, V);
for (int l = 0; l < LANE_COUNT; ++l) {
    r.data[0][l] = hm[l];
    r.data[1][l] = dm[l];
    r.data[2][l] = kf[l];
    r.data[3][l] = f[l];
    r.data[4][l] = v[l];
}
#else
const T* verts[3] = {&p0.c[0], &p1.c[0], &p2.c[0]};
for (int l = 0; l < LANE_COUNT; ++l) {
    for (int K = 0; K < 3; ++K) {
        const T wx = x0 - verts[K][0], wy = py - verts[K][1];
        const T s = T(l) * fr.data[K][0] + (wx * fr.data[K][0] + wy * fr.data[K][1]);
        const T h = T(l) * fr.data[K][2] + (wx * fr.data[K][2] + wy * fr.data[K][3]);
        const T sc = s < T(0) ? T(0) : (s > fr.data[K][4] ? fr.data[K][4] : s);
        const T d = h * h + (s - sc) * (s - sc);
        if (K == 0 || d < r.data[1][l]) {
            r.data[1][l] = d;
            r.data[2][l] = T(K);
        }
        if (K == 0 || h < r.data[0][l]) r.data[0][l] = h;
    }
    const T x = r.data[1][l] * inv_sigma;
    const T y = wp::exp(-(x < T(80) ? x : T(80)));
    const T sg = T(1) / (T(1) + y);
    const bool ins = r.data[0][l] >= T(0);
    r.data[3][l] = ins ? y * sg : sg;
    r.data[4][l] = ins ? sg : sg - T(1);
}
#endif
return r;
