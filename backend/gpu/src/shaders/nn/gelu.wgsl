// GELU, exact (erf) form, in place: x · (1 + erf(x/√2)) / 2, with the CPU kernel's rational erf.

struct Params {
    len: u32,
    // Invocations per dispatch row.
    per_row: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;

fn erf(v: f32) -> f32 {
    let t = clamp(v, -4.0, 4.0);
    let t2 = t * t;
    var a = -2.7261423e-10;
    a = a * t2 + 2.7706814e-8;
    a = a * t2 + -2.1010241e-6;
    a = a * t2 + -5.6925064e-5;
    a = a * t2 + -7.3499063e-4;
    a = a * t2 + -2.9546e-3;
    a = a * t2 + -1.6096033e-2;
    a = a * t;
    var q = -1.4566072e-5;
    q = q * t2 + -2.1337406e-4;
    q = q * t2 + -1.682827e-3;
    q = q * t2 + -7.3733294e-3;
    q = q * t2 + -1.426474e-2;
    return a / q;
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.y * p.per_row + id.x;
    if (i >= p.len) {
        return;
    }
    let v = x[i];
    x[i] = 0.5 * v * (1.0 + erf(v * 0.70710678118654752));
}
