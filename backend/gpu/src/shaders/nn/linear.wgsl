// y[m, n] = x[m, k] · w[n, k]ᵀ (+ bias[n]) (+ y[m, n] when accumulating: a residual), PyTorch's
// Linear layout; y's rows are `y_stride` wide and these n columns start at `y_col0` (a layer whose
// weight exceeds a binding is run as several of its output columns). The tile is `tile.wgsl`'s.
// The weights are `Weight`s: f32, or f16 where the device has `shader-f16` (the pipeline is then
// built with `enable f16;` and the alias swapped, `crate::nn`); arithmetic is f32 either way.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // bit 0: add bias; bit 1: add into y.
    flags: u32,
    y_stride: u32,
    y_col0: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
alias Weight = f32;
@group(0) @binding(2) var<storage, read> w: array<Weight>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) group: vec3<u32>,
    @builtin(local_invocation_id) local: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = group.y * TILE;
    let col0 = group.x * TILE;
    var acc: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = 0.0;
    }
    let tiles = (p.k + TK - 1u) / TK;
    for (var t = 0u; t < tiles; t++) {
        let k0 = t * TK;
        // 256 invocations stage 1,024 values of each operand, 4 each.
        for (var e = 0u; e < 4u; e++) {
            let idx = li + e * 256u;
            let r = idx / TK;
            let kk = idx % TK;
            let gk = k0 + kk;
            var xv = 0.0;
            if (row0 + r < p.m && gk < p.k) {
                xv = x[(row0 + r) * p.k + gk];
            }
            xs[r * TK + kk] = xv;
            var wv = 0.0;
            if (col0 + r < p.n && gk < p.k) {
                wv = f32(w[(col0 + r) * p.k + gk]);
            }
            ws[r * TK + kk] = wv;
        }
        workgroupBarrier();
        multiply_staged(local, &acc);
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = row0 + local.y * 4u + i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + local.x * 4u + j;
            if (r < p.m && c < p.n) {
                var v = acc[i * 4u + j];
                if ((p.flags & 1u) != 0u) {
                    v += bias[c];
                }
                let at = r * p.y_stride + p.y_col0 + c;
                if ((p.flags & 2u) != 0u) {
                    v += y[at];
                }
                y[at] = v;
            }
        }
    }
}
