// Multi-head attention softmax(q·kᵀ)·v with RoPE2D applied to q (times `scale`) and k as they are
// read, flash-style: no score matrix, keys and values streamed through workgroup memory 16 at a
// time with a running (online) softmax per query. Operands are heads side by side in token rows
// (q/k/v read in place from a qkv projection): head h of token t of batch item b at
// (b·tokens + t)·stride + offset + h·d. The result is [batch·q_tokens, heads·d], row-major.
// Each invocation holds one query (d ≤ 64, a multiple of 4); a workgroup, 64 queries of one head.

struct Params {
    q_tokens: u32,
    k_tokens: u32,
    heads: u32,
    d: u32,
    q_stride: u32,
    q_offset: u32,
    k_stride: u32,
    k_offset: u32,
    v_stride: u32,
    v_offset: u32,
    scale: f32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
// RoPE tables [tokens, d] of the queries' and the keys' positions.
@group(0) @binding(4) var<storage, read> cos_q: array<f32>;
@group(0) @binding(5) var<storage, read> sin_q: array<f32>;
@group(0) @binding(6) var<storage, read> cos_k: array<f32>;
@group(0) @binding(7) var<storage, read> sin_k: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;

const QUERIES: u32 = 64u;
const KEYS: u32 = 16u;
const MAX_D: u32 = 64u;

var<workgroup> ks: array<f32, 1024>;
var<workgroup> vs: array<f32, 1024>;

// Element j of a head rotated as the CPU's `rope_in_place`: per half of the head, the first
// quarter pairs with the second.
fn rotated_q(base: u32, table: u32, j: u32) -> f32 {
    let quarter = p.d / 4u;
    let within = j % (2u * quarter);
    if (within < quarter) {
        return q[base + j] * cos_q[table + j] + (-q[base + j + quarter]) * sin_q[table + j];
    }
    return q[base + j] * cos_q[table + j] + q[base + j - quarter] * sin_q[table + j];
}

fn rotated_k(base: u32, table: u32, j: u32) -> f32 {
    let quarter = p.d / 4u;
    let within = j % (2u * quarter);
    if (within < quarter) {
        return k[base + j] * cos_k[table + j] + (-k[base + j + quarter]) * sin_k[table + j];
    }
    return k[base + j] * cos_k[table + j] + k[base + j - quarter] * sin_k[table + j];
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let bh = group.y;
    let b = bh / p.heads;
    let h = bh % p.heads;
    let d = p.d;
    let t = group.x * QUERIES + li;
    let valid = t < p.q_tokens;
    var qv: array<f32, 64>;
    var acc: array<f32, 64>;
    for (var j = 0u; j < MAX_D; j++) {
        qv[j] = 0.0;
        acc[j] = 0.0;
    }
    if (valid) {
        let base = (b * p.q_tokens + t) * p.q_stride + p.q_offset + h * d;
        for (var j = 0u; j < d; j++) {
            qv[j] = rotated_q(base, t * d, j) * p.scale;
        }
    }
    var best = -3.0e38;
    var total = 0.0;
    let tiles = (p.k_tokens + KEYS - 1u) / KEYS;
    for (var tile = 0u; tile < tiles; tile++) {
        let first = tile * KEYS;
        // 64 invocations stage up to 16 keys × d values of k (rotated) and of v.
        for (var e = li; e < KEYS * d; e += QUERIES) {
            let key = first + e / d;
            let j = e % d;
            var kv = 0.0;
            var vv = 0.0;
            if (key < p.k_tokens) {
                let kb = (b * p.k_tokens + key) * p.k_stride + p.k_offset + h * d;
                kv = rotated_k(kb, key * d, j);
                vv = v[(b * p.k_tokens + key) * p.v_stride + p.v_offset + h * d + j];
            }
            ks[e] = kv;
            vs[e] = vv;
        }
        workgroupBarrier();
        let count = min(KEYS, p.k_tokens - first);
        var scores: array<f32, 16>;
        var top = best;
        for (var i = 0u; i < count; i++) {
            var s = 0.0;
            for (var j = 0u; j < d; j++) {
                s = fma(qv[j], ks[i * d + j], s);
            }
            scores[i] = s;
            top = max(top, s);
        }
        // Rescale what was summed so far to the new maximum, then add this tile.
        let correction = exp(best - top);
        total *= correction;
        for (var j = 0u; j < d; j++) {
            acc[j] *= correction;
        }
        for (var i = 0u; i < count; i++) {
            let weight = exp(scores[i] - top);
            total += weight;
            for (var j = 0u; j < d; j++) {
                acc[j] = fma(weight, vs[i * d + j], acc[j]);
            }
        }
        best = top;
        workgroupBarrier();
    }
    if (valid) {
        let row = (b * p.q_tokens + t) * (p.heads * d) + h * d;
        let inv = 1.0 / total;
        for (var j = 0u; j < d; j++) {
            out[row + j] = acc[j] * inv;
        }
    }
}
