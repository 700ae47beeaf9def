// nonneg(i): i, promised >= 0 (kernels/common.py). Lets the compiler drop Warp's wrapping of a
// negative array index. Pasted into a wp.func_native body.
__builtin_assume(i >= 0);
return i;
