// exp(-x) for x in [0, 80] on all lanes (float32): Cephes' expf, within 2 ulp.
// Pasted into seg_lanes.h by kernels/lanes.py (the lane count replaced as there).
{
    typedef int VI __attribute__((ext_vector_type(LANE_COUNT)));
    const V z = -x;
    const V n = __builtin_elementwise_floor(z * T(1.44269504088896341) + T(0.5));
    const V u = (z - n * T(0.693359375)) + n * T(2.12194440e-4);
    V p = (V)T(1.9875691500e-4);
    p = p * u + T(1.3981999507e-3);
    p = p * u + T(8.3334519073e-3);
    p = p * u + T(4.1665795894e-2);
    p = p * u + T(1.6666665459e-1);
    p = p * u + T(5.0000001201e-1);
    p = p * u * u + u + T(1);
    y = p * __builtin_bit_cast(V, (__builtin_convertvector(n, VI) + 127) << 23);
}
