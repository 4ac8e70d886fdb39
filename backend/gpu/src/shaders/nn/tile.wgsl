// The register tile both matrix-product kernels (`linear.wgsl`, `conv.wgsl`) share, prepended to
// each: 64 × 64 outputs a workgroup of 16 × 16 invocations, 4 × 4 an invocation, through 64 × 16
// tiles of the two operands staged in workgroup memory (8 KiB, within the downlevel 16 KiB limit).

const TILE: u32 = 64u;
const TK: u32 = 16u;

// Rows of the left operand (output rows) and of the right one (output columns), TK values each.
var<workgroup> xs: array<f32, 1024>;
var<workgroup> ws: array<f32, 1024>;

// acc += the staged tiles' product for this invocation's 4 × 4 outputs.
fn multiply_staged(local: vec3<u32>, acc: ptr<function, array<f32, 16>>) {
    for (var kk = 0u; kk < TK; kk++) {
        var a: array<f32, 4>;
        var b: array<f32, 4>;
        for (var i = 0u; i < 4u; i++) {
            a[i] = xs[(local.y * 4u + i) * TK + kk];
            b[i] = ws[(local.x * 4u + i) * TK + kk];
        }
        for (var i = 0u; i < 4u; i++) {
            for (var j = 0u; j < 4u; j++) {
                (*acc)[i * 4u + j] = fma(a[i], b[j], (*acc)[i * 4u + j]);
            }
        }
    }
}

