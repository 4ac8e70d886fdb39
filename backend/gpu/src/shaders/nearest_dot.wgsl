// For each query descriptor, the index of the target with the largest dot product (the smallest index
// on ties): the look-ups of fast reciprocal nearest neighbours. Descriptors come zero-padded to 32
// floats (8 vec4); dot products are fused multiply-adds over the dimensions in order, as the CPU
// kernel computes them (the padding adds exact zeros). Targets pass through workgroup memory in
// tiles of 64. A dispatch covers targets first..first+count and folds them into the running best in
// `state` (value bits, index): Mesa's software rasterisers stop any loop after 65,535 iterations.

struct Params {
    queries: u32,
    first: u32,
    count: u32,
    row: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> queries: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> targets: array<vec4<f32>>;
// Per query: bitcast best value, best index (0xffffffff before any target).
@group(0) @binding(3) var<storage, read_write> state: array<u32>;

const TILE: u32 = 64u;
const NONE: u32 = 0xffffffffu;
var<workgroup> tile: array<vec4<f32>, 512>; // TILE targets x 8 vec4

fn fma4(a: vec4<f32>, b: vec4<f32>, s: f32) -> f32 {
    return fma(a.w, b.w, fma(a.z, b.z, fma(a.y, b.y, fma(a.x, b.x, s))));
}

@compute @workgroup_size(64)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = gid.y * params.row + gid.x;
    // Invocations past the last query compute on the last one (and store nothing).
    let qb = min(i, params.queries - 1u) * 8u;
    let q0 = queries[qb];
    let q1 = queries[qb + 1u];
    let q2 = queries[qb + 2u];
    let q3 = queries[qb + 3u];
    let q4 = queries[qb + 4u];
    let q5 = queries[qb + 5u];
    let q6 = queries[qb + 6u];
    let q7 = queries[qb + 7u];
    var best = bitcast<f32>(0xff800000u); // -inf
    var best_index = NONE;
    if (i < params.queries && params.first > 0u) {
        best = bitcast<f32>(state[2u * i]);
        best_index = state[2u * i + 1u];
    }
    for (var base = 0u; base < params.count; base += TILE) {
        let n = min(TILE, params.count - base);
        if (lid < n) {
            let src = (params.first + base + lid) * 8u;
            let dst = lid * 8u;
            tile[dst] = targets[src];
            tile[dst + 1u] = targets[src + 1u];
            tile[dst + 2u] = targets[src + 2u];
            tile[dst + 3u] = targets[src + 3u];
            tile[dst + 4u] = targets[src + 4u];
            tile[dst + 5u] = targets[src + 5u];
            tile[dst + 6u] = targets[src + 6u];
            tile[dst + 7u] = targets[src + 7u];
        }
        workgroupBarrier();
        for (var t = 0u; t < n; t++) {
            let o = t * 8u;
            var s = 0.0;
            s = fma4(q0, tile[o], s);
            s = fma4(q1, tile[o + 1u], s);
            s = fma4(q2, tile[o + 2u], s);
            s = fma4(q3, tile[o + 3u], s);
            s = fma4(q4, tile[o + 4u], s);
            s = fma4(q5, tile[o + 5u], s);
            s = fma4(q6, tile[o + 6u], s);
            s = fma4(q7, tile[o + 7u], s);
            if (s > best || best_index == NONE) {
                best = s;
                best_index = params.first + base + t;
            }
        }
        workgroupBarrier();
    }
    if (i < params.queries) {
        state[2u * i] = bitcast<u32>(best);
        state[2u * i + 1u] = best_index;
    }
}
