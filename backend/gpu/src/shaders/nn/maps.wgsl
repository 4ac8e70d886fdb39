// Element-wise work on channels-last maps, one invocation per output value:
// mode 0: ×2 bilinear upsampling with aligned corners (the CPU path's taps and arithmetic);
// mode 1: crop to the top-left h_out × w_out;
// mode 2: depth to space, `[h, w, f·f·c]` → `[f·h, f·w, c]` (channel (i·f + j)·c + ch of pixel
//         (y, x) to channel ch of pixel (f·y + i, f·x + j));
// mode 3: y += x (same shape).

struct Params {
    mode: u32,
    h_in: u32,
    w_in: u32,
    c: u32,
    h_out: u32,
    w_out: u32,
    factor: u32,
    // Invocations per dispatch row.
    per_row: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

// Source taps of output index `o` of a ×2 align-corners resampling of `n` values.
fn taps(o: u32, n: u32) -> vec3<f32> {
    var scale = 0.0;
    if (2u * n > 1u) {
        scale = (f32(n) - 1.0) / (f32(2u * n) - 1.0);
    }
    let src = scale * f32(o);
    let i0 = min(u32(src), n - 1u);
    var i1 = i0;
    if (i0 + 1u < n) {
        i1 = i0 + 1u;
    }
    let l1 = src - f32(i0);
    return vec3<f32>(f32(i0), f32(i1), l1);
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.y * p.per_row + id.x;
    let total = p.h_out * p.w_out * p.c;
    if (i >= total) {
        return;
    }
    let ch = i % p.c;
    let px = i / p.c;
    let oy = px / p.w_out;
    let ox = px % p.w_out;
    if (p.mode == 0u) {
        let ty = taps(oy, p.h_in);
        let tx = taps(ox, p.w_in);
        let y0 = u32(ty.x);
        let y1 = u32(ty.y);
        let x0 = u32(tx.x);
        let x1 = u32(tx.y);
        let hy1 = ty.z;
        let hy0 = 1.0 - hy1;
        let lx1 = tx.z;
        let lx0 = 1.0 - lx1;
        let a = x[(y0 * p.w_in + x0) * p.c + ch];
        let b = x[(y0 * p.w_in + x1) * p.c + ch];
        let d = x[(y1 * p.w_in + x0) * p.c + ch];
        let e = x[(y1 * p.w_in + x1) * p.c + ch];
        y[i] = hy0 * (lx0 * a + lx1 * b) + hy1 * (lx0 * d + lx1 * e);
    } else if (p.mode == 1u) {
        y[i] = x[(oy * p.w_in + ox) * p.c + ch];
    } else if (p.mode == 2u) {
        let f = p.factor;
        let sy = oy / f;
        let sx = ox / f;
        let within = (oy % f) * f + ox % f;
        y[i] = x[(sy * p.w_in + sx) * (f * f * p.c) + within * p.c + ch];
    } else {
        y[i] = y[i] + x[i];
    }
}
