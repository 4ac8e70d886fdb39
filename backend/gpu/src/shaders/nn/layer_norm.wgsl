// Layer norm of each row: (x − mean) / sqrt(var + eps) · w + b, biased variance (as PyTorch), both
// moments in two passes as the CPU kernel. One workgroup per row.

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
    // Workgroups per dispatch row (rows beyond 65,535 wrap into y).
    per_row: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const GROUP: u32 = 256u;
var<workgroup> part: array<f32, 256>;

fn reduce(li: u32) -> f32 {
    workgroupBarrier();
    for (var s = GROUP / 2u; s > 0u; s = s / 2u) {
        if (li < s) {
            part[li] += part[li + s];
        }
        workgroupBarrier();
    }
    let total = part[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let row = group.y * p.per_row + group.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.cols;
    var s = 0.0;
    for (var c = li; c < p.cols; c += GROUP) {
        s += x[base + c];
    }
    part[li] = s;
    let mean = reduce(li) / f32(p.cols);
    var q = 0.0;
    for (var c = li; c < p.cols; c += GROUP) {
        let d = x[base + c] - mean;
        q += d * d;
    }
    part[li] = q;
    let inv = 1.0 / sqrt(reduce(li) / f32(p.cols) + p.eps);
    for (var c = li; c < p.cols; c += GROUP) {
        y[base + c] = (x[base + c] - mean) * inv * w[c] + b[c];
    }
}
