// cost(u) = min over sources m of (|u - m| + c_m): the dense WayPixel costmap (Eq. 5) and the bridging
// costs (Eq. 3). One invocation per query point; sources pass through workgroup memory in tiles.
// A dispatch covers sources first..first+count and folds them into the running minimum in `costs`
// (Mesa's software rasterisers stop any loop after 65,535 iterations, so no loop here may run longer
// than one chunk).

struct Params {
    queries: u32,
    first: u32,
    count: u32,
    // Invocations per row of the dispatch grid (large problems dispatch in two dimensions).
    row: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// xyz = the query's 3D point; w = 1 for a valid point, 0 for none (the answer is +inf).
@group(0) @binding(1) var<storage, read> queries: array<vec4<f32>>;
// xyz = the source's 3D point; w = its cost.
@group(0) @binding(2) var<storage, read> sources: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> costs: array<f32>;

const TILE: u32 = 256u;
var<workgroup> tile: array<vec4<f32>, 256>;

@compute @workgroup_size(256)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = gid.y * params.row + gid.x;
    let inf = bitcast<f32>(0x7f800000u);
    var q = vec4<f32>(0.0, 0.0, 0.0, 0.0);
    var best = inf;
    if (i < params.queries) {
        q = queries[i];
        if (params.first > 0u) {
            best = costs[i];
        }
    }
    for (var base = 0u; base < params.count; base += TILE) {
        // Every invocation takes part in loading and in both barriers (uniform control flow).
        let j = base + lid;
        if (j < params.count) {
            tile[lid] = sources[params.first + j];
        }
        workgroupBarrier();
        let n = min(TILE, params.count - base);
        for (var k = 0u; k < n; k++) {
            let s = tile[k];
            let d = q.xyz - s.xyz;
            best = min(best, sqrt(d.x * d.x + d.y * d.y + d.z * d.z) + s.w);
        }
        workgroupBarrier();
    }
    if (i < params.queries) {
        if (q.w > 0.5) {
            costs[i] = best;
        } else {
            costs[i] = inf;
        }
    }
}
