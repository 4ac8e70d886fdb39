// The simulator's camera as a render pipeline: RGB (packed in a u32), camera depth and instance ids
// of a level pinhole camera, the same images as mnav_sim's CPU renderer (render.rs).
//
// The rasteriser only proposes pixels: every triangle is drawn a little larger than its surface,
// and each fragment runs the CPU renderer's own test for its pixel's ray against the surface the
// triangle belongs to (a box, a mesh triangle, the floor or the ceiling), so coverage, depth and
// texture coordinates come from the ray-casting formulas, not from interpolation; the depth test
// orders fragments by that depth.

struct Camera {
    // Pose: position (x, z), forward (cos yaw, sin yaw), right (-sin yaw, cos yaw).
    position: vec2<f32>,
    forward: vec2<f32>,
    right: vec2<f32>,
    // Height of the optical centre, focal length (pixels), near plane (metres).
    eye: f32,
    focal: f32,
    principal: vec2<f32>,
    size: vec2<f32>,
    near: f32,
    pad0: f32,
    pad1: f32,
    pad2: f32,
}

// Where a mesh texture lies in `texels`: first texel, width, height.
struct TextureSlot {
    offset: u32,
    width: u32,
    height: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> camera: Camera;
@group(0) @binding(1) var<storage, read> texels: array<u32>;
@group(0) @binding(2) var<storage, read> slots: array<TextureSlot>;

// What a triangle belongs to. Its rasterised triangle is only a slightly enlarged cover; each
// fragment decides, with the CPU renderer's own test on the pixel's ray, whether and where the
// surface is hit.
struct Surface {
    // (kind, instance, material, seed or texture slot).
    info: vec4<u32>,
    // Box: footprint (min x, min z, max x, max z). Mesh triangle: v0. Plane: (y, 0, 0, 0).
    a: vec4<f32>,
    // Box: (y0, y1, 0, 0). Mesh triangle: e1 = v1 - v0.
    b: vec4<f32>,
    // Mesh triangle: e2 = v2 - v0.
    c: vec4<f32>,
    // Mesh triangle: vertex colours.
    colour0: vec4<f32>,
    colour1: vec4<f32>,
    colour2: vec4<f32>,
    // Mesh triangle: texture coordinates (uv0, uv1), (uv2, 0, 0).
    uv01: vec4<f32>,
    uv2: vec4<f32>,
}

@group(0) @binding(3) var<storage, read> surfaces: array<Surface>;

// Kinds.
const BOX: u32 = 0u;
const MESH_TRIANGLE: u32 = 1u;
const FLOOR: u32 = 2u;
const CEILING: u32 = 3u;

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat) surface: u32,
}

// Materials: mnav_sim::texture's looks (smooth, then the interior ones) and a mesh's colours.
const PROCEDURAL: u32 = 0u;
const VERTEX_COLOUR: u32 = 1u;
const TEXTURED: u32 = 2u;
const INTERIOR_FLOOR: u32 = 3u;
const INTERIOR_CEILING: u32 = 4u;
const INTERIOR_WALL: u32 = 5u;
const INTERIOR_FURNITURE: u32 = 6u;

@vertex
fn vs_main(@builtin(vertex_index) index: u32, @location(0) position: vec3<f32>) -> VertexOut {
    // world_to_camera: x right, y down, z forward.
    let d = vec2<f32>(position.x - camera.position.x, position.z - camera.position.y);
    let x = dot(d, camera.right);
    let y = camera.eye - position.y;
    let z = dot(d, camera.forward);
    // Pixel u = cx + f x / z, v = cy + f y / z, in clip space with w = z; the clip z keeps
    // everything nearer than the near plane out and nothing farther (depth comes from the fragment).
    let cu = camera.principal.x * z + camera.focal * x;
    let cv = camera.principal.y * z + camera.focal * y;
    var out: VertexOut;
    out.clip = vec4<f32>(2.0 * cu / camera.size.x - z, z - 2.0 * cv / camera.size.y, z - camera.near, z);
    // Triangles are drawn unindexed, three vertices each.
    out.surface = index / 3u;
    return out;
}

struct FragmentOut {
    @location(0) rgb: u32,
    @location(1) depth: f32,
    @location(2) instance: u32,
    @builtin(frag_depth) order: f32,
}

// The CPU renderer's procedural textures (mnav_sim texture.rs, formula for formula).
fn hash(x0: u32) -> u32 {
    var x = x0;
    x = x ^ (x >> 16u);
    x = x * 0x7feb352du;
    x = x ^ (x >> 15u);
    x = x * 0x846ca68bu;
    x = x ^ (x >> 16u);
    return x;
}

fn lattice(seed: u32, i: i32, j: i32) -> f32 {
    let h = hash(seed ^ (bitcast<u32>(i) * 0x9e3779b9u) ^ (bitcast<u32>(j) * 0x85ebca6bu));
    return f32(h >> 8u) / 16777216.0;
}

fn floor_i32(x: f32) -> i32 {
    let t = i32(x);
    return t - select(0, 1, x < f32(t));
}

fn value_noise(seed: u32, x: f32, y: f32) -> f32 {
    let i = floor_i32(x);
    let j = floor_i32(y);
    let fx = x - f32(i);
    let fy = y - f32(j);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = lattice(seed, i, j);
    let b = lattice(seed, i + 1, j);
    let c = lattice(seed, i, j + 1);
    let e = lattice(seed, i + 1, j + 1);
    let top = a + (b - a) * sx;
    let bottom = c + (e - c) * sx;
    return top + (bottom - top) * sy;
}

fn colour_of(v: u32) -> vec3<f32> {
    return vec3<f32>(f32(v & 0xffu), f32((v >> 8u) & 0xffu), f32((v >> 16u) & 0xffu));
}

fn fract_f(x: f32) -> f32 {
    return x - f32(floor_i32(x));
}

// a + (b - a) k, as texture.rs `mix` (WGSL's mix is written differently).
fn blend(a: vec3<f32>, b: vec3<f32>, k: f32) -> vec3<f32> {
    return a + (b - a) * k;
}

fn grey(v: f32) -> vec3<f32> {
    return vec3<f32>(v, v, v);
}

const WOOD_LIGHT = vec3<f32>(196.0, 150.0, 98.0);
const WOOD_DARK = vec3<f32>(104.0, 66.0, 38.0);
const GROUT = vec3<f32>(188.0, 186.0, 180.0);
const FRAME = vec3<f32>(42.0, 36.0, 30.0);
const LAMP = vec3<f32>(252.0, 248.0, 230.0);

fn smooth_rgb(h: u32, c0: vec3<f32>, c1: vec3<f32>, uv: vec2<f32>) -> vec3<f32> {
    let scale = 1.5 + f32(h >> 24u) / 64.0;
    var t = value_noise(h, uv.x * scale, uv.y * scale);
    let grain = lattice(h ^ 0xabcdu, floor_i32(uv.x * 50.0), floor_i32(uv.y * 50.0));
    let pattern = h % 3u;
    if pattern == 1u {
        let s = (uv.x + uv.y * 0.3) * (4.0 + f32(h % 7u));
        let stripes = s - f32(floor_i32(s));
        t = 0.7 * t + 0.3 * select(0.0, 1.0, stripes > 0.5);
    } else if pattern == 2u {
        let tile = (floor_i32(uv.x * 3.0) + floor_i32(uv.y * 3.0)) & 1;
        t = 0.75 * t + 0.25 * f32(tile);
    }
    let k = clamp(t * 0.85 + grain * 0.15, 0.0, 1.0);
    return blend(c0, c1, k);
}

fn floor_rgb(h: u32, c0: vec3<f32>, c1: vec3<f32>, uv: vec2<f32>) -> vec3<f32> {
    let u = uv.x;
    let v = uv.y;
    let fine = lattice(h ^ 0xabcdu, floor_i32(u * 100.0), floor_i32(v * 25.0));
    if (h & 1u) == 0u {
        let width = 0.14 + f32((h >> 4u) & 7u) * 0.01;
        let length = 1.0 + f32((h >> 7u) & 3u) * 0.3;
        let i = floor_i32(u / width);
        let across = u / width - f32(i);
        let shifted = (v + lattice(h ^ 3u, i, 0) * length) / length;
        let j = floor_i32(shifted);
        let along = (shifted - f32(j)) * length;
        let tone = lattice(h ^ 5u, i, j);
        let streaks = value_noise(h ^ 0x1234u, u * 40.0, v * 2.0);
        let t = 0.35 * tone + 0.45 * streaks + 0.2 * fine;
        let wood = blend(blend(WOOD_DARK, WOOD_LIGHT, 0.3 + 0.5 * lattice(h, 0, 0)), c0, 0.15);
        let c = blend(wood * 0.7, wood, t);
        if across < 0.03 || along < 0.004 {
            return c * 0.45;
        }
        return c;
    }
    let size = 0.3 + f32((h >> 4u) & 3u) * 0.1;
    let iu = floor_i32(u / size);
    let iv = floor_i32(v / size);
    let du = u - f32(iu) * size;
    let dv = v - f32(iv) * size;
    if du < 0.006 || dv < 0.006 {
        return GROUT * (0.9 + 0.1 * fine);
    }
    let base = blend(blend(c0, c1, 0.5), grey(200.0), 0.4);
    let tone = 0.9 + 0.2 * lattice(h ^ 9u, iu, iv);
    let marble = value_noise(h, u * 6.0, v * 6.0);
    let speckle = lattice(h ^ 0x77u, floor_i32(u * 120.0), floor_i32(v * 120.0));
    return base * (tone * (0.8 + 0.15 * marble + 0.1 * speckle));
}

fn ceiling_rgb(h: u32, c0: vec3<f32>, uv: vec2<f32>) -> vec3<f32> {
    let u = uv.x;
    let v = uv.y;
    let du = fract_f(u / 2.5) * 2.5 - 1.25;
    let dv = fract_f(v / 2.5) * 2.5 - 1.25;
    let r2 = du * du + dv * dv;
    if r2 < 0.04 {
        return LAMP;
    }
    let paint = blend(c0, grey(240.0), 0.75);
    if r2 < 0.0484 {
        return paint * 0.6;
    }
    let fine = lattice(h ^ 0xabcdu, floor_i32(u * 200.0), floor_i32(v * 200.0));
    return paint * (0.95 + 0.04 * value_noise(h, u * 2.0, v * 2.0) + 0.03 * fine);
}

fn wall_rgb(h: u32, c0: vec3<f32>, uv: vec2<f32>, vertical: bool) -> vec3<f32> {
    let u = uv.x;
    let v = uv.y;
    let fine = lattice(h ^ 0xabcdu, floor_i32(u * 200.0), floor_i32(v * 200.0));
    let paint = blend(c0, grey(235.0), 0.55);
    let plaster = paint * (0.9 + 0.07 * value_noise(h, u * 3.0, v * 3.0) + 0.05 * fine);
    if !vertical {
        return plaster;
    }
    if v < 0.1 {
        let board = select(WOOD_DARK, grey(238.0), ((h >> 3u) & 1u) == 0u);
        let shade = select(0.92 + 0.08 * fine, 0.7, v >= 0.09);
        return board * shade;
    }
    let k = floor_i32(u / 1.7);
    let x = u - f32(k) * 1.7;
    if lattice(h ^ 21u, k, 0) > 0.5 && x >= 0.45 && x < 1.25 && v >= 1.15 && v < 1.75 {
        if x < 0.48 || x >= 1.22 || v < 1.18 || v >= 1.72 {
            return FRAME;
        }
        let cell = hash(h ^ (bitcast<u32>(k) * 0x2545f491u));
        let t = value_noise(cell, x * 8.0, v * 8.0);
        let bands = f32(floor_i32(t * 4.0)) * 0.25;
        return blend(colour_of(hash(cell ^ 11u)), colour_of(hash(cell ^ 12u)), bands);
    }
    return plaster;
}

fn furniture_rgb(h: u32, c0: vec3<f32>, uv: vec2<f32>, vertical: bool) -> vec3<f32> {
    let u = uv.x;
    let v = uv.y;
    let pattern = h % 3u;
    if pattern == 0u {
        let rings = (v * 0.5 + value_noise(h, u * 1.5, v * 0.4) * 2.5) * 7.0;
        let band = fract_f(rings);
        let fine = lattice(h ^ 0xabcdu, floor_i32(u * 300.0), floor_i32(v * 60.0));
        let wood = blend(blend(WOOD_DARK, WOOD_LIGHT, lattice(h, 1, 0)), c0, 0.2);
        return wood * (0.6 + 0.3 * band * band + 0.1 * fine);
    }
    if pattern == 1u {
        let weave = (floor_i32(u * 250.0) + floor_i32(v * 250.0)) & 1;
        let folds = value_noise(h, u * 4.0, v * 4.0);
        let cloth = blend(c0, grey(128.0), 0.3);
        return cloth * (0.7 + 0.25 * folds + 0.06 * f32(weave));
    }
    let fine = lattice(h ^ 0xabcdu, floor_i32(u * 200.0), floor_i32(v * 200.0));
    let groove = fract_f(u / 0.45) < 0.025 || (vertical && fract_f(v / 0.4) < 0.03);
    let panel = c0 * (0.85 + 0.1 * fine);
    if groove {
        return panel * 0.5;
    }
    return panel;
}

// texture.rs `Texture::rgb` for a procedural material.
fn procedural_rgb(material: u32, seed: u32, uv: vec2<f32>, vertical: bool) -> vec3<u32> {
    let h = hash(seed + 0x51ed270bu);
    let c0 = colour_of(hash(h ^ 1u));
    let c1 = colour_of(hash(h ^ 2u));
    var c: vec3<f32>;
    if material == INTERIOR_FLOOR {
        c = floor_rgb(h, c0, c1, uv);
    } else if material == INTERIOR_CEILING {
        c = ceiling_rgb(h, c0, uv);
    } else if material == INTERIOR_WALL {
        c = wall_rgb(h, c0, uv, vertical);
    } else if material == INTERIOR_FURNITURE {
        c = furniture_rgb(h, c0, uv, vertical);
    } else {
        c = smooth_rgb(h, c0, c1, uv);
    }
    return vec3<u32>(clamp(c, vec3<f32>(0.0), vec3<f32>(255.0)));
}

fn texel(slot: TextureSlot, i: i32, j: i32) -> vec3<f32> {
    let w = i32(slot.width);
    let h = i32(slot.height);
    let ii = ((i % w) + w) % w;
    let jj = ((j % h) + h) % h;
    return colour_of(texels[slot.offset + u32(jj * w + ii)]);
}

// MeshTexture::sample: bilinear, wrapping, RGB in [0, 1].
fn sample_texture(index: u32, uv: vec2<f32>) -> vec3<f32> {
    let slot = slots[index];
    if slot.width == 0u || slot.height == 0u {
        return vec3<f32>(1.0);
    }
    let x = (uv.x - floor(uv.x)) * f32(slot.width) - 0.5;
    let y = (uv.y - floor(uv.y)) * f32(slot.height) - 0.5;
    let x0 = floor(x);
    let y0 = floor(y);
    let fx = x - x0;
    let fy = y - y0;
    let i = i32(x0);
    let j = i32(y0);
    let a = texel(slot, i, j);
    let b = texel(slot, i + 1, j);
    let c = texel(slot, i, j + 1);
    let d = texel(slot, i + 1, j + 1);
    let top = a + (b - a) * fx;
    let bottom = c + (d - c) * fx;
    return (top + (bottom - top) * fy) / 255.0;
}

// What the CPU renderer's per-surface test gives for one ray: hit or not, depth, texture
// coordinates (procedural surfaces) or barycentric weights of vertices 1 and 2 (mesh triangles).
struct Hit {
    hit: bool,
    t: f32,
    uv: vec2<f32>,
    // A box's side (uv is (along, height)).
    vertical: bool,
}

fn miss() -> Hit {
    return Hit(false, 0.0, vec2<f32>(0.0), false);
}

// render.rs `slab` and the box branch of `nearest_surface`, for the ray origin + t (dir.x, ·, dir.y)
// at height eye - b t.
fn hit_box(s: Surface, origin: vec2<f32>, dir: vec2<f32>, b: f32) -> Hit {
    let lo = s.a.xy;
    let hi = s.a.zw;
    var t0 = -3.4028235e38;
    var t1 = 3.4028235e38;
    var axis = 0u;
    for (var k = 0u; k < 2u; k = k + 1u) {
        if abs(dir[k]) < 1e-12 {
            if origin[k] < lo[k] || origin[k] > hi[k] {
                return miss();
            }
            continue;
        }
        let inv = 1.0 / dir[k];
        let p = (lo[k] - origin[k]) * inv;
        let q = (hi[k] - origin[k]) * inv;
        let near = min(p, q);
        let far = max(p, q);
        if near > t0 {
            t0 = near;
            axis = k;
        }
        t1 = min(t1, far);
    }
    if !(t0 <= t1 && t1 > 0.0) {
        return miss();
    }
    let eye = camera.eye;
    let y0 = s.b.x;
    let y1 = s.b.y;
    let t_enter = max(t0, 0.0);
    let y_enter = eye - b * t_enter;
    var t: f32;
    var uv: vec2<f32>;
    var vertical = false;
    if t0 > 0.0 && y_enter >= y0 && y_enter <= y1 {
        let p = origin + dir * t_enter;
        t = t_enter;
        uv = vec2<f32>(select(p.x, p.y, axis == 0u), y_enter);
        vertical = true;
    } else if y_enter > y1 && b > 0.0 {
        t = (eye - y1) / b;
        if t > t1 {
            return miss();
        }
        uv = origin + dir * t;
    } else if y_enter < y0 && b < 0.0 {
        t = (y0 - eye) / -b;
        if t > t1 {
            return miss();
        }
        uv = origin + dir * t;
    } else {
        return miss();
    }
    if !(t > 0.0) {
        return miss();
    }
    return Hit(true, t, uv, vertical);
}

// mesh.rs `moller_trumbore` (both sides, the same barycentric slack) with t > 1e-4.
fn hit_triangle(s: Surface, origin: vec3<f32>, dir: vec3<f32>) -> Hit {
    let e1 = s.b.xyz;
    let e2 = s.c.xyz;
    let p = cross(dir, e2);
    let det = dot(e1, p);
    if abs(det) < 1e-12 {
        return miss();
    }
    let inv = 1.0 / det;
    let q0 = origin - s.a.xyz;
    let b1 = dot(q0, p) * inv;
    let slack = 1e-6;
    if b1 < -slack || b1 > 1.0 + slack {
        return miss();
    }
    let q = cross(q0, e1);
    let b2 = dot(dir, q) * inv;
    if b2 < -slack || b1 + b2 > 1.0 + slack {
        return miss();
    }
    let t = dot(e2, q) * inv;
    if !(t > 1e-4) {
        return miss();
    }
    return Hit(true, t, vec2<f32>(b1, b2), false);
}

@fragment
fn fs_main(in: VertexOut) -> FragmentOut {
    // This pixel's camera ray (a, b, 1) in the world: its parameter t is the camera depth.
    let a = (in.clip.x - camera.principal.x) / camera.focal;
    let b = (in.clip.y - camera.principal.y) / camera.focal;
    let dir2 = camera.forward + a * camera.right;
    let origin2 = camera.position;
    let s = surfaces[in.surface];
    let kind = s.info.x;
    var hit: Hit;
    if kind == BOX {
        hit = hit_box(s, origin2, dir2, b);
    } else if kind == MESH_TRIANGLE {
        let origin = vec3<f32>(origin2.x, camera.eye, origin2.y);
        hit = hit_triangle(s, origin, vec3<f32>(dir2.x, -b, dir2.y));
    } else if kind == FLOOR && b > 0.0 {
        let t = camera.eye / b;
        hit = Hit(true, t, origin2 + dir2 * t, false);
    } else if kind == CEILING && b < 0.0 {
        let t = (s.a.x - camera.eye) / -b;
        hit = Hit(true, t, origin2 + dir2 * t, false);
    } else {
        hit = miss();
    }
    if !hit.hit {
        discard;
    }

    var rgb: vec3<u32>;
    let material = s.info.z;
    if material == PROCEDURAL || material >= INTERIOR_FLOOR {
        rgb = procedural_rgb(material, s.info.w, hit.uv, hit.vertical);
    } else {
        // mesh.rs `shade`: vertex colours interpolated, times the texture.
        let b1 = hit.uv.x;
        let b2 = hit.uv.y;
        let b0 = 1.0 - b1 - b2;
        var c = b0 * s.colour0.xyz + b1 * s.colour1.xyz + b2 * s.colour2.xyz;
        if material == TEXTURED {
            let uv = b0 * s.uv01.xy + b1 * s.uv01.zw + b2 * s.uv2.xy;
            c = c * sample_texture(s.info.w, uv);
        }
        rgb = vec3<u32>(clamp(c * 255.0 + 0.5, vec3<f32>(0.0), vec3<f32>(255.0)));
    }
    var out: FragmentOut;
    out.rgb = rgb.x | (rgb.y << 8u) | (rgb.z << 16u);
    out.depth = hit.t;
    out.instance = s.info.y;
    // Monotonic in t and inside [0, 1) for every t >= 0: no far plane.
    out.order = hit.t / (hit.t + 1.0);
    return out;
}
