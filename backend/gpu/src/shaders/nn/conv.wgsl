// A square 2-D convolution on channels-last maps as an implicit matrix product: output pixels are
// rows (M = h_out·w_out), output channels columns (N = c_out), and the reduction runs over
// (ky, kx, c_in) (K = k·k·c_in), the input patch gathered while staging (no patch matrix). Zero
// padding; optionally ReLU on the input as read, a bias, and a residual map added to the output.
// The tile is `tile.wgsl`'s, as `linear.wgsl`'s.

struct Params {
    h_in: u32,
    w_in: u32,
    c_in: u32,
    h_out: u32,
    w_out: u32,
    c_out: u32,
    k: u32,
    stride: u32,
    pad: u32,
    // bit 0: add bias; bit 1: ReLU on the input; bit 2: add the residual map.
    flags: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
// [c_out, k·k·c_in], the reduction in (ky, kx, c_in) order.
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

fn input_at(m: u32, kidx: u32) -> f32 {
    let oy = m / p.w_out;
    let ox = m % p.w_out;
    let tap = kidx / p.c_in;
    let ci = kidx % p.c_in;
    let ky = tap / p.k;
    let kx = tap % p.k;
    let iy = i32(oy * p.stride + ky) - i32(p.pad);
    let ix = i32(ox * p.stride + kx) - i32(p.pad);
    if (iy < 0 || ix < 0 || iy >= i32(p.h_in) || ix >= i32(p.w_in)) {
        return 0.0;
    }
    let v = x[(u32(iy) * p.w_in + u32(ix)) * p.c_in + ci];
    if ((p.flags & 2u) != 0u) {
        return max(v, 0.0);
    }
    return v;
}

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) group: vec3<u32>,
    @builtin(local_invocation_id) local: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let m_total = p.h_out * p.w_out;
    let n_total = p.c_out;
    let k_total = p.k * p.k * p.c_in;
    let row0 = group.y * TILE;
    let col0 = group.x * TILE;
    var acc: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = 0.0;
    }
    let tiles = (k_total + TK - 1u) / TK;
    for (var t = 0u; t < tiles; t++) {
        let k0 = t * TK;
        for (var e = 0u; e < 4u; e++) {
            let idx = li + e * 256u;
            let r = idx / TK;
            let kk = idx % TK;
            let gk = k0 + kk;
            var xv = 0.0;
            if (row0 + r < m_total && gk < k_total) {
                xv = input_at(row0 + r, gk);
            }
            xs[r * TK + kk] = xv;
            var wv = 0.0;
            if (col0 + r < n_total && gk < k_total) {
                wv = w[(col0 + r) * k_total + gk];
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
            if (r < m_total && c < n_total) {
                var v = acc[i * 4u + j];
                if ((p.flags & 1u) != 0u) {
                    v += bias[c];
                }
                if ((p.flags & 4u) != 0u) {
                    v += residual[r * n_total + c];
                }
                y[r * n_total + c] = v;
            }
        }
    }
}
