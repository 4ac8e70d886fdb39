//! Walkable space from a triangle soup, as navigation-mesh builders find it (Recast, Habitat):
//! a height field of square cells, the surfaces in each cell a robot can stand on, and the
//! connected regions they form.
//!
//! 1. Every triangle is clipped to every cell its footprint touches (conservatively: a face on a
//!    cell's edge counts in both cells); its height range inside the cell is a *span*.
//! 2. A span of a triangle no steeper than [`WalkConfig::max_slope_degrees`] offers a surface at
//!    its top (either winding: exports flip floors). Surfaces closer than [`WalkConfig::low`] are
//!    one. A surface is walkable when no span reaches into the band from `low` to
//!    [`WalkConfig::clearance`] above it (what stands there is an obstacle); it is *covered* when
//!    some span lies wholly above the band (a ceiling: indoors).
//! 3. Walkable surfaces of 4-neighbouring cells whose heights differ by at most
//!    [`WalkConfig::climb`] are joined; the connected sets are [`Region`]s.
//! 4. [`HeightField::levels`] are the storeys: regions with enough covered area (a room's, and a
//!    fair share of the largest), lowest first.
//!
//! Pure: no I/O. [`HeightField::brute_force_surfaces`] is the definition the tests check against.

use mnav_core::union_find::UnionFind;

use crate::scene::Rect;

/// What a robot can stand on and pass under.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WalkConfig {
    /// Side of a cell (metres).
    pub cell: f32,
    /// Largest height step between neighbouring cells a robot climbs (metres).
    pub climb: f32,
    /// Steepest surface that is a floor (degrees from horizontal).
    pub max_slope_degrees: f32,
    /// Geometry less than this above a surface does not block (metres).
    pub low: f32,
    /// Geometry up to this above a surface blocks (metres).
    pub clearance: f32,
}

impl Default for WalkConfig {
    fn default() -> Self {
        Self {
            cell: 0.025,
            climb: 0.05,
            max_slope_degrees: 30.0,
            low: crate::mesh::PROXY_LOW,
            clearance: crate::mesh::PROXY_HIGH,
        }
    }
}

/// Smallest covered area of a storey (square metres): a small room's.
pub const MIN_LEVEL_AREA: f32 = 4.0;
/// A storey's covered area is at least this share of the largest region's.
pub const LEVEL_SHARE: f32 = 0.2;
/// Clearance (metres) of a room's core: doorways are at most twice as wide.
pub const ROOM_CORE: f32 = 0.6;
/// Smallest area (square metres) of a room's core.
pub const MIN_ROOM_CORE: f32 = 0.5;
/// Most cells a height field may have (guards against a file in millimetres read as metres).
pub const MAX_CELLS: usize = 40_000_000;

/// A walkable surface in one cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    pub height: f32,
    /// Something lies above the clearance band (a ceiling).
    pub covered: bool,
    /// Index into [`HeightField::regions`].
    pub region: u32,
}

/// A connected walkable region.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// Median surface height (metres).
    pub height: f32,
    pub cells: usize,
    /// Cells with a ceiling above them.
    pub covered_cells: usize,
    /// Cell index bounds, inclusive: `[ix0, iz0, ix1, iz1]`.
    pub cell_bounds: [usize; 4],
}

/// A storey: a region and its height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Level {
    pub region: u32,
    pub height: f32,
    /// Covered area (square metres).
    pub area: f32,
}

/// The floor's height under each cell of one region (a level), from [`HeightField::floor_map`]:
/// what the camera stands on, a mount height above it.
#[derive(Debug, Clone, PartialEq)]
pub struct FloorMap {
    origin: [f32; 2],
    cell: f32,
    nx: usize,
    nz: usize,
    /// Row-major; NaN where the region has no surface.
    heights: Vec<f32>,
}

impl FloorMap {
    /// The floor's height at a floor-plan point: its cell's, `None` outside the region.
    pub fn height_at(&self, p: [f32; 2]) -> Option<f32> {
        let fx = (p[0] - self.origin[0]) / self.cell;
        let fz = (p[1] - self.origin[1]) / self.cell;
        if !(fx >= 0.0 && fz >= 0.0) {
            return None;
        }
        let (ix, iz) = (fx as usize, fz as usize);
        if ix >= self.nx || iz >= self.nz {
            return None;
        }
        let h = self.heights[iz * self.nx + ix];
        (!h.is_nan()).then_some(h)
    }

    /// Largest distance of the floor from height 0 (metres): 0 for a level that is one flat floor.
    pub fn relief(&self) -> f32 {
        self.heights
            .iter()
            .filter(|h| !h.is_nan())
            .fold(0.0, |m: f32, h| m.max(h.abs()))
    }
}

/// Walkable surfaces on a grid of cells, and their regions.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightField {
    pub origin: [f32; 2],
    pub cell: f32,
    pub nx: usize,
    pub nz: usize,
    /// Surfaces of cell `iz * nx + ix` are `surfaces[start[i]..start[i + 1]]`, lowest first.
    start: Vec<u32>,
    surfaces: Vec<Surface>,
    pub regions: Vec<Region>,
}

/// Why a height field cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WalkError {
    #[error(
        "the geometry spans {width:.0} × {depth:.0} m: {cells} cells of {cell} m, more than {max}; is the scale right?"
    )]
    TooLarge {
        width: f32,
        depth: f32,
        cell: f32,
        cells: usize,
        max: usize,
    },
}

/// One triangle's height range within a cell, and whether the triangle is floor-like.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Span {
    lo: f32,
    hi: f32,
    flat: bool,
}

/// Clips a polygon (x, y, z) to `sign · (p[axis] − at) >= 0`, keeping points on the line.
fn clip(poly: &[[f32; 3]], axis: usize, at: f32, sign: f32, out: &mut Vec<[f32; 3]>) {
    out.clear();
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        let (da, db) = (sign * (a[axis] - at), sign * (b[axis] - at));
        if da >= 0.0 {
            out.push(a);
        }
        if (da > 0.0 && db < 0.0) || (da < 0.0 && db > 0.0) {
            let t = da / (da - db);
            let mut p = [0.0; 3];
            for k in 0..3 {
                p[k] = a[k] + (b[k] - a[k]) * t;
            }
            p[axis] = at;
            out.push(p);
        }
    }
}

/// Height range of a triangle within the closed rectangle `[x0, x1] × [z0, z1]`, if it meets it.
fn span_in_cell(tri: &[[f32; 3]; 3], x0: f32, x1: f32, z0: f32, z1: f32) -> Option<(f32, f32)> {
    let mut a: Vec<[f32; 3]> = tri.to_vec();
    let mut b = Vec::with_capacity(8);
    clip(&a, 0, x0, 1.0, &mut b);
    clip(&b, 0, x1, -1.0, &mut a);
    clip(&a, 2, z0, 1.0, &mut b);
    clip(&b, 2, z1, -1.0, &mut a);
    if a.is_empty() {
        return None;
    }
    let lo = a.iter().fold(f32::INFINITY, |m, p| m.min(p[1]));
    let hi = a.iter().fold(f32::NEG_INFINITY, |m, p| m.max(p[1]));
    Some((lo, hi))
}

fn is_flat(tri: &[[f32; 3]; 3], cos_slope: f32) -> bool {
    let n = crate::mesh::triangle_normal(tri);
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    len > 0.0 && n[1].abs() >= cos_slope * len
}

/// The walkable surfaces (height, covered) a cell's spans offer (step 2 of the module docs).
fn surfaces_of(spans: &[Span], config: &WalkConfig) -> Vec<(f32, bool)> {
    let mut tops: Vec<f32> = spans.iter().filter(|s| s.flat).map(|s| s.hi).collect();
    tops.sort_by(f32::total_cmp);
    // Surfaces closer than `low` are one (the highest of them).
    let mut merged: Vec<f32> = Vec::with_capacity(tops.len());
    for t in tops {
        match merged.last_mut() {
            Some(last) if t - *last < config.low => *last = t,
            _ => merged.push(t),
        }
    }
    merged
        .into_iter()
        .filter_map(|h| {
            let blocked = spans
                .iter()
                .any(|s| s.hi > h + config.low && s.lo < h + config.clearance);
            (!blocked).then(|| (h, spans.iter().any(|s| s.lo >= h + config.clearance)))
        })
        .collect()
}

impl HeightField {
    /// Builds the height field of `triangles` over `bounds` (the floor plan, x and z).
    pub fn build(triangles: &[[[f32; 3]; 3]], bounds: Rect, config: &WalkConfig) -> Result<Self, WalkError> {
        let cell = config.cell;
        let nx = ((bounds.width() / cell).ceil() as usize).max(1);
        let nz = ((bounds.depth() / cell).ceil() as usize).max(1);
        if nx.saturating_mul(nz) > MAX_CELLS {
            return Err(WalkError::TooLarge {
                width: bounds.width(),
                depth: bounds.depth(),
                cell,
                cells: nx.saturating_mul(nz),
                max: MAX_CELLS,
            });
        }
        let origin = bounds.min;
        let cos_slope = config.max_slope_degrees.to_radians().cos();
        // Spans bucketed per cell.
        let mut per_cell: Vec<Vec<Span>> = vec![Vec::new(); nx * nz];
        let index = |v: f32, o: f32, n: usize| (((v - o) / cell).floor().max(0.0) as usize).min(n - 1);
        for tri in triangles {
            let flat = is_flat(tri, cos_slope);
            let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
            for p in tri {
                lo = [lo[0].min(p[0]), lo[1].min(p[2])];
                hi = [hi[0].max(p[0]), hi[1].max(p[2])];
            }
            if hi[0] < origin[0] || hi[1] < origin[1] || lo[0] > bounds.max[0] || lo[1] > bounds.max[1] {
                continue;
            }
            let (ix0, ix1) = (index(lo[0], origin[0], nx), index(hi[0], origin[0], nx));
            let (iz0, iz1) = (index(lo[1], origin[1], nz), index(hi[1], origin[1], nz));
            for iz in iz0..=iz1 {
                let z0 = origin[1] + iz as f32 * cell;
                for ix in ix0..=ix1 {
                    let x0 = origin[0] + ix as f32 * cell;
                    if let Some((lo, hi)) = span_in_cell(tri, x0, x0 + cell, z0, z0 + cell) {
                        per_cell[iz * nx + ix].push(Span { lo, hi, flat });
                    }
                }
            }
        }
        let mut start = Vec::with_capacity(nx * nz + 1);
        let mut surfaces = Vec::new();
        for spans in &per_cell {
            start.push(surfaces.len() as u32);
            for (height, covered) in surfaces_of(spans, config) {
                surfaces.push(Surface {
                    height,
                    covered,
                    region: 0,
                });
            }
        }
        start.push(surfaces.len() as u32);
        drop(per_cell);
        let mut field = Self {
            origin,
            cell,
            nx,
            nz,
            start,
            surfaces,
            regions: Vec::new(),
        };
        field.label_regions(config.climb);
        Ok(field)
    }

    fn range(&self, i: usize) -> std::ops::Range<usize> {
        self.start[i] as usize..self.start[i + 1] as usize
    }

    /// Surfaces of cell `(ix, iz)`, lowest first.
    pub fn surfaces(&self, ix: usize, iz: usize) -> &[Surface] {
        &self.surfaces[self.range(iz * self.nx + ix)]
    }

    /// The cell holding a floor-plan point.
    pub fn cell_of(&self, p: [f32; 2]) -> Option<(usize, usize)> {
        let fx = (p[0] - self.origin[0]) / self.cell;
        let fz = (p[1] - self.origin[1]) / self.cell;
        (fx >= 0.0 && fz >= 0.0 && (fx as usize) < self.nx && (fz as usize) < self.nz)
            .then_some((fx as usize, fz as usize))
    }

    /// The rectangle of cell `(ix, iz)`.
    pub fn cell_rect(&self, ix: usize, iz: usize) -> Rect {
        let x0 = self.origin[0] + ix as f32 * self.cell;
        let z0 = self.origin[1] + iz as f32 * self.cell;
        Rect::new(x0, z0, x0 + self.cell, z0 + self.cell)
    }

    fn label_regions(&mut self, climb: f32) {
        let mut sets = UnionFind::new(self.surfaces.len());
        for iz in 0..self.nz {
            for ix in 0..self.nx {
                let here = self.range(iz * self.nx + ix);
                for (jx, jz) in [(ix + 1, iz), (ix, iz + 1)] {
                    if jx >= self.nx || jz >= self.nz {
                        continue;
                    }
                    let there = self.range(jz * self.nx + jx);
                    for a in here.clone() {
                        for b in there.clone() {
                            if (self.surfaces[a].height - self.surfaces[b].height).abs() <= climb {
                                sets.union(a as u32, b as u32);
                            }
                        }
                    }
                }
            }
        }
        // Roots in order of first appearance become region ids.
        let mut id_of_root = vec![u32::MAX; self.surfaces.len()];
        let mut heights: Vec<Vec<f32>> = Vec::new();
        let mut regions: Vec<Region> = Vec::new();
        for iz in 0..self.nz {
            for ix in 0..self.nx {
                for s in self.range(iz * self.nx + ix) {
                    let root = sets.find(s as u32) as usize;
                    if id_of_root[root] == u32::MAX {
                        id_of_root[root] = regions.len() as u32;
                        regions.push(Region {
                            height: 0.0,
                            cells: 0,
                            covered_cells: 0,
                            cell_bounds: [ix, iz, ix, iz],
                        });
                        heights.push(Vec::new());
                    }
                    let id = id_of_root[root];
                    let surface = &mut self.surfaces[s];
                    surface.region = id;
                    let r = &mut regions[id as usize];
                    r.cells += 1;
                    r.covered_cells += usize::from(surface.covered);
                    r.cell_bounds = [
                        r.cell_bounds[0].min(ix),
                        r.cell_bounds[1].min(iz),
                        r.cell_bounds[2].max(ix),
                        r.cell_bounds[3].max(iz),
                    ];
                    heights[id as usize].push(surface.height);
                }
            }
        }
        for (r, mut h) in regions.iter_mut().zip(heights) {
            let mid = h.len() / 2;
            h.select_nth_unstable_by(mid, f32::total_cmp);
            r.height = h[mid];
        }
        self.regions = regions;
    }

    /// Area of `cells` cells (square metres).
    pub fn area(&self, cells: usize) -> f32 {
        cells as f32 * self.cell * self.cell
    }

    /// The storeys, lowest first (see the module docs).
    pub fn levels(&self) -> Vec<Level> {
        self.levels_by(|r| r.covered_cells)
    }

    /// Levels by their whole area, ceilings or not: for meshes that have none (a scan cut open, an
    /// architect's model without its roof), where [`HeightField::levels`] finds nothing.
    pub fn open_levels(&self) -> Vec<Level> {
        self.levels_by(|r| r.cells)
    }

    fn levels_by(&self, cells: impl Fn(&Region) -> usize) -> Vec<Level> {
        let largest = self.regions.iter().map(&cells).max().unwrap_or(0);
        let least = self.area(largest) * LEVEL_SHARE;
        let mut levels: Vec<Level> = self
            .regions
            .iter()
            .enumerate()
            .map(|(i, r)| Level {
                region: i as u32,
                height: r.height,
                area: self.area(cells(r)),
            })
            .filter(|l| l.area >= MIN_LEVEL_AREA && l.area >= least)
            .collect();
        levels.sort_by(|a, b| a.height.total_cmp(&b.height));
        levels
    }

    /// Per cell (row-major), whether it has a surface of `region`.
    pub fn mask(&self, region: u32) -> Vec<bool> {
        (0..self.nx * self.nz)
            .map(|i| self.surfaces[self.range(i)].iter().any(|s| s.region == region))
            .collect()
    }

    /// Rectangles covering exactly the cells of `region`'s cell bounds that have no surface of the
    /// region (greedy: a run along x grown along z while the whole run stays blocked).
    pub fn blocked_rectangles(&self, region: u32) -> Vec<Rect> {
        let [bx0, bz0, bx1, bz1] = self.regions[region as usize].cell_bounds;
        let mask = self.mask(region);
        let blocked = |ix: usize, iz: usize| !mask[iz * self.nx + ix];
        let mut covered = vec![false; self.nx * self.nz];
        let mut out = Vec::new();
        for iz in bz0..=bz1 {
            let mut ix = bx0;
            while ix <= bx1 {
                if !blocked(ix, iz) || covered[iz * self.nx + ix] {
                    ix += 1;
                    continue;
                }
                let mut ix1 = ix;
                while ix1 <= bx1 && blocked(ix1, iz) && !covered[iz * self.nx + ix1] {
                    ix1 += 1;
                }
                let mut iz1 = iz + 1;
                while iz1 <= bz1 && (ix..ix1).all(|x| blocked(x, iz1) && !covered[iz1 * self.nx + x]) {
                    iz1 += 1;
                }
                for z in iz..iz1 {
                    for x in ix..ix1 {
                        covered[z * self.nx + x] = true;
                    }
                }
                let lo = self.cell_rect(ix, iz).min;
                let hi = self.cell_rect(ix1 - 1, iz1 - 1).max;
                out.push(Rect::new(lo[0], lo[1], hi[0], hi[1]));
                ix = ix1;
            }
        }
        out
    }

    /// The floor-plan rectangle of `region`'s cells.
    pub fn region_rect(&self, region: u32) -> Rect {
        let [x0, z0, x1, z1] = self.regions[region as usize].cell_bounds;
        let (lo, hi) = (self.cell_rect(x0, z0).min, self.cell_rect(x1, z1).max);
        Rect::new(lo[0], lo[1], hi[0], hi[1])
    }

    /// Per cell of `region`, its distance (metres) to the nearest cell outside the region or the
    /// grid (a chamfer transform with steps 1 and √2 cells: within 8 % of the Euclidean distance);
    /// 0 outside the region.
    pub fn clearance(&self, region: u32) -> Vec<f32> {
        let (nx, nz) = (self.nx, self.nz);
        let mask = self.mask(region);
        let mut d: Vec<f32> = mask
            .iter()
            .map(|&m| if m { f32::INFINITY } else { 0.0 })
            .collect();
        let diagonal = std::f32::consts::SQRT_2;
        let at = |d: &[f32], x: isize, z: isize| {
            if x < 0 || z < 0 || x as usize >= nx || z as usize >= nz {
                0.0
            } else {
                d[z as usize * nx + x as usize]
            }
        };
        for pass in 0..2 {
            let (order, sign): (Vec<usize>, isize) = if pass == 0 {
                ((0..nx * nz).collect(), -1)
            } else {
                ((0..nx * nz).rev().collect(), 1)
            };
            for i in order {
                if d[i] == 0.0 {
                    continue;
                }
                let (x, z) = ((i % nx) as isize, (i / nx) as isize);
                let best = [
                    at(&d, x + sign, z) + 1.0,
                    at(&d, x, z + sign) + 1.0,
                    at(&d, x + sign, z + sign) + diagonal,
                    at(&d, x - sign, z + sign) + diagonal,
                ]
                .into_iter()
                .fold(d[i], f32::min);
                d[i] = best;
            }
        }
        // Distances are to the blocked cell's centre; a cell's own half is free.
        d.iter()
            .map(|&c| if c > 0.0 { (c - 0.5) * self.cell } else { 0.0 })
            .collect()
    }

    /// Rooms of `region`: the connected parts of it with at least `core` metres of clearance
    /// (doorways, narrower than `2 · core`, cut them apart), each as the rectangle of its part
    /// grown by `core`; parts under [`MIN_ROOM_CORE`] are dropped. In scan order.
    pub fn rooms(&self, region: u32, core: f32) -> Vec<Rect> {
        let (nx, nz) = (self.nx, self.nz);
        let clearance = self.clearance(region);
        let inside: Vec<bool> = clearance.iter().map(|&c| c >= core).collect();
        let mut seen = vec![false; nx * nz];
        let mut rooms = Vec::new();
        for start in 0..nx * nz {
            if !inside[start] || seen[start] {
                continue;
            }
            seen[start] = true;
            let mut stack = vec![start];
            let (mut lo, mut hi) = ([usize::MAX; 2], [0usize; 2]);
            let mut cells = 0usize;
            while let Some(i) = stack.pop() {
                cells += 1;
                let (x, z) = (i % nx, i / nx);
                lo = [lo[0].min(x), lo[1].min(z)];
                hi = [hi[0].max(x), hi[1].max(z)];
                let mut visit = |j: usize| {
                    if inside[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                };
                if x > 0 {
                    visit(i - 1);
                }
                if x + 1 < nx {
                    visit(i + 1);
                }
                if z > 0 {
                    visit(i - nx);
                }
                if z + 1 < nz {
                    visit(i + nx);
                }
            }
            if self.area(cells) < MIN_ROOM_CORE {
                continue;
            }
            let (a, b) = (self.cell_rect(lo[0], lo[1]).min, self.cell_rect(hi[0], hi[1]).max);
            rooms.push(Rect::new(a[0], a[1], b[0], b[1]).inflated(core));
        }
        rooms
    }

    /// The surface of `region` in cell `(ix, iz)`, if any.
    pub fn surface_in(&self, ix: usize, iz: usize, region: u32) -> Option<&Surface> {
        self.surfaces(ix, iz).iter().find(|s| s.region == region)
    }

    /// The heights of `region`'s surfaces over its cell bounds, less `base` (the level's height,
    /// which the loader moves to y = 0): where the camera stands on a ramp or a raised floor.
    pub fn floor_map(&self, region: u32, base: f32) -> FloorMap {
        let [x0, z0, x1, z1] = self.regions[region as usize].cell_bounds;
        let (nx, nz) = (x1 + 1 - x0, z1 + 1 - z0);
        let mut heights = Vec::with_capacity(nx * nz);
        for iz in z0..=z1 {
            for ix in x0..=x1 {
                heights.push(
                    self.surface_in(ix, iz, region)
                        .map_or(f32::NAN, |s| s.height - base),
                );
            }
        }
        FloorMap {
            origin: self.cell_rect(x0, z0).min,
            cell: self.cell,
            nx,
            nz,
            heights,
        }
    }

    /// Step 2 of the module docs for one cell, straight from every triangle: the reference the
    /// tests hold [`HeightField::build`] to.
    pub fn brute_force_surfaces(
        triangles: &[[[f32; 3]; 3]],
        cell: Rect,
        config: &WalkConfig,
    ) -> Vec<(f32, bool)> {
        let cos_slope = config.max_slope_degrees.to_radians().cos();
        let spans: Vec<Span> = triangles
            .iter()
            .filter_map(|t| {
                span_in_cell(t, cell.min[0], cell.max[0], cell.min[1], cell.max[1]).map(|(lo, hi)| Span {
                    lo,
                    hi,
                    flat: is_flat(t, cos_slope),
                })
            })
            .collect();
        surfaces_of(&spans, config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn quad(x0: f32, z0: f32, x1: f32, z1: f32, y: f32) -> [[[f32; 3]; 3]; 2] {
        [
            [[x0, y, z0], [x1, y, z0], [x1, y, z1]],
            [[x0, y, z0], [x1, y, z1], [x0, y, z1]],
        ]
    }

    /// The faces of a closed box.
    fn cuboid(x0: f32, z0: f32, x1: f32, z1: f32, y0: f32, y1: f32) -> Vec<[[f32; 3]; 3]> {
        let mut t = Vec::new();
        t.extend(quad(x0, z0, x1, z1, y0));
        t.extend(quad(x0, z0, x1, z1, y1));
        let side = |a: [f32; 2], b: [f32; 2]| {
            [
                [[a[0], y0, a[1]], [b[0], y0, b[1]], [b[0], y1, b[1]]],
                [[a[0], y0, a[1]], [b[0], y1, b[1]], [a[0], y1, a[1]]],
            ]
        };
        t.extend(side([x0, z0], [x1, z0]));
        t.extend(side([x1, z0], [x1, z1]));
        t.extend(side([x1, z1], [x0, z1]));
        t.extend(side([x0, z1], [x0, z0]));
        t
    }

    #[test]
    fn a_room_with_a_table_a_stair_and_a_storey_above() {
        let mut tris = Vec::new();
        // Ground floor 6 × 4 m at y = 0 with a ceiling slab at 2.5–2.7 whose top is the upper floor.
        tris.extend(quad(0.0, 0.0, 6.0, 4.0, 0.0));
        tris.extend(cuboid(0.0, 0.0, 6.0, 4.0, 2.5, 2.7));
        // A 1 × 1 m table (a solid block 0.75 m high) and a 2 cm rug the robot rolls over.
        tris.extend(cuboid(2.0, 1.0, 3.0, 2.0, 0.0, 0.75));
        tris.extend(cuboid(4.0, 1.0, 5.0, 2.0, 0.0, 0.02));
        // A roof over the upper floor.
        tris.extend(quad(0.0, 0.0, 6.0, 4.0, 5.2));
        let config = WalkConfig::default();
        let field = HeightField::build(&tris, Rect::new(0.0, 0.0, 6.0, 4.0), &config).unwrap();
        let levels = field.levels();
        assert_eq!(levels.len(), 2, "{levels:?}");
        assert!(levels[0].height.abs() < 1e-6 && (levels[1].height - 2.7).abs() < 1e-6);
        let ground = levels[0].region;
        let cell_at = |x: f32, z: f32| field.cell_of([x, z]).unwrap();
        let (ix, iz) = cell_at(2.5, 1.5);
        assert!(
            field.surface_in(ix, iz, ground).is_none(),
            "under the table is blocked"
        );
        let (ix, iz) = cell_at(4.5, 1.5);
        let rug = field.surface_in(ix, iz, ground).expect("the rug is climbed");
        assert!((rug.height - 0.02).abs() < 1e-6 && rug.covered);
        // The ground floor's map: the rug raises the floor, under the table is none, and the upper
        // floor is measured from its own height.
        let floor = field.floor_map(ground, levels[0].height);
        assert_eq!(floor.height_at([1.0, 3.0]), Some(0.0));
        assert!((floor.height_at([4.5, 1.5]).unwrap() - 0.02).abs() < 1e-6);
        assert_eq!(floor.height_at([2.5, 1.5]), None);
        assert_eq!(floor.height_at([-1.0, 1.5]), None);
        assert!((floor.relief() - 0.02).abs() < 1e-6);
        let upper = field.floor_map(levels[1].region, levels[1].height);
        assert_eq!((upper.height_at([1.0, 3.0]), upper.relief()), (Some(0.0), 0.0));
        // 24 m² less the table and the cells its sides touch.
        let area = field.area(field.regions[ground as usize].cells);
        assert!((22.5..23.0).contains(&area), "{area}");
        // Over the table: its top (a small region of its own, not a level), the upper floor and
        // the roof (walkable, but open to the sky: no level either).
        let (ix, iz) = cell_at(2.5, 1.5);
        let column: Vec<(f32, bool)> = field
            .surfaces(ix, iz)
            .iter()
            .map(|s| (s.height, s.covered))
            .collect();
        assert_eq!(column, vec![(0.75, true), (2.7, true), (5.2, false)]);
        let table = field.surfaces(ix, iz)[0].region;
        assert!(table != ground && levels.iter().all(|l| l.region != table));
        // The blocked rectangles cover exactly the ground floor's blocked cells.
        let rects = field.blocked_rectangles(ground);
        for iz in 0..field.nz {
            for ix in 0..field.nx {
                let c = field.cell_rect(ix, iz).centre();
                let inside = rects.iter().filter(|r| r.contains(c)).count();
                let walkable = field.surface_in(ix, iz, ground).is_some();
                assert_eq!(inside, usize::from(!walkable), "cell {ix} {iz}");
            }
        }
    }

    #[test]
    fn rooms_are_the_parts_a_doorway_cuts_apart() {
        // Two 4 × 3 m rooms side by side, a 0.1 m wall at x = 4 with a 0.9 m doorway.
        let mut tris = quad(0.0, 0.0, 8.1, 3.0, 0.0).to_vec();
        tris.extend(cuboid(4.0, 0.0, 4.1, 1.0, 0.0, 2.5));
        tris.extend(cuboid(4.0, 1.9, 4.1, 3.0, 0.0, 2.5));
        let field = HeightField::build(&tris, Rect::new(0.0, 0.0, 8.1, 3.0), &WalkConfig::default()).unwrap();
        let region = field.surfaces(10, 10)[0].region;
        let clearance = field.clearance(region);
        let (ix, iz) = field.cell_of([2.0, 1.5]).unwrap();
        let c = clearance[iz * field.nx + ix];
        assert!((c - 1.5).abs() < 0.1, "room middle: {c}");
        let (ix, iz) = field.cell_of([4.05, 1.45]).unwrap();
        assert!(clearance[iz * field.nx + ix] < 0.5, "doorway");
        let rooms = field.rooms(region, ROOM_CORE);
        assert_eq!(rooms.len(), 2, "{rooms:?}");
        // The cores bulge toward the doorway a little; the rooms' middles are the rooms'.
        for (room, centre) in rooms.iter().zip([[2.0, 1.5], [6.05, 1.5]]) {
            let c = room.centre();
            assert!(
                (c[0] - centre[0]).abs() < 0.15 && (c[1] - centre[1]).abs() < 0.05,
                "{room:?}"
            );
            assert!(
                room.min[1].abs() < 0.05 && (room.max[1] - 3.0).abs() < 0.05,
                "{room:?}"
            );
        }
    }

    #[test]
    fn a_file_far_too_large_is_refused_before_allocating() {
        let tris = quad(0.0, 0.0, 50_000.0, 40_000.0, 0.0);
        let err = HeightField::build(
            &tris,
            Rect::new(0.0, 0.0, 50_000.0, 40_000.0),
            &WalkConfig::default(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("50000 × 40000 m"), "{err}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// A triangle's span in a cell holds every point of the triangle inside the cell, and
        /// points near its ends; a triangle no sample lands in is one the clip finds small there.
        #[test]
        fn spans_bound_the_triangle_inside_the_cell(
            t in proptest::array::uniform9(-1.0f32..1.0),
            c in proptest::array::uniform2(-0.6f32..0.4),
        ) {
            let tri = [[t[0], t[1], t[2]], [t[3], t[4], t[5]], [t[6], t[7], t[8]]];
            let (x0, z0, x1, z1) = (c[0], c[1], c[0] + 0.3, c[1] + 0.3);
            let span = span_in_cell(&tri, x0, x1, z0, z1);
            let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
            let n = 200;
            for i in 0..=n {
                for j in 0..=(n - i) {
                    let (a, b) = (i as f32 / n as f32, j as f32 / n as f32);
                    let p: Vec<f32> = (0..3).map(|k| tri[0][k] + a * (tri[1][k] - tri[0][k]) + b * (tri[2][k] - tri[0][k])).collect();
                    if p[0] >= x0 && p[0] <= x1 && p[2] >= z0 && p[2] <= z1 {
                        lo = lo.min(p[1]);
                        hi = hi.max(p[1]);
                    }
                }
            }
            if lo.is_finite() {
                let (slo, shi) = span.expect("a sample lies in the cell");
                prop_assert!(slo <= lo + 1e-4 && shi >= hi - 1e-4, "{:?} vs {} {}", span, lo, hi);
                // The clip is exact: its ends are within a sample step of the samples'.
                let step = 2.0 * t.iter().fold(0.0f32, |m, v| m.max(v.abs())) * 4.0 / n as f32;
                prop_assert!(slo >= lo - step - 1e-3 && shi <= hi + step + 1e-3, "{:?} vs {} {}", span, lo, hi);
            }
        }

        /// Random boxes and slanted triangles: every cell's surfaces are exactly what the
        /// definition gives from all triangles, and the regions join exactly the neighbours
        /// within the climb (checked by a flood fill).
        #[test]
        fn cells_agree_with_the_definition(
            boxes in proptest::collection::vec(
                (0.0f32..2.0, 0.0f32..2.0, 0.05f32..1.0, 0.05f32..1.0, -0.1f32..0.3, 0.0f32..1.5),
                1..6,
            ),
            slants in proptest::collection::vec(
                proptest::array::uniform9(-0.2f32..2.4),
                0..4,
            ),
        ) {
            let mut tris = quad(0.0, 0.0, 2.0, 2.0, 0.0).to_vec();
            for (x, z, w, d, y0, h) in boxes {
                tris.extend(cuboid(x, z, x + w, z + d, y0, y0 + h));
            }
            for s in slants {
                tris.push([[s[0], s[1] * 0.3, s[2]], [s[3], s[4] * 0.3, s[5]], [s[6], s[7] * 0.3, s[8]]]);
            }
            let config = WalkConfig { cell: 0.1, ..WalkConfig::default() };
            let bounds = Rect::new(0.0, 0.0, 2.0, 2.0);
            let field = HeightField::build(&tris, bounds, &config).unwrap();
            for iz in 0..field.nz {
                for ix in 0..field.nx {
                    let want = HeightField::brute_force_surfaces(&tris, field.cell_rect(ix, iz), &config);
                    let got: Vec<(f32, bool)> = field.surfaces(ix, iz).iter().map(|s| (s.height, s.covered)).collect();
                    prop_assert_eq!(got, want);
                }
            }
            // Flood fill from every surface over neighbours within the climb.
            let n = field.nx * field.nz;
            let mut seen: Vec<Vec<bool>> = (0..n).map(|i| vec![false; field.surfaces(i % field.nx, i / field.nx).len()]).collect();
            for i in 0..n {
                for k in 0..seen[i].len() {
                    if seen[i][k] {
                        continue;
                    }
                    let region = field.surfaces(i % field.nx, i / field.nx)[k].region;
                    let mut stack = vec![(i, k)];
                    seen[i][k] = true;
                    let mut filled = 0;
                    while let Some((c, s)) = stack.pop() {
                        filled += 1;
                        let (cx, cz) = (c % field.nx, c / field.nx);
                        let here = field.surfaces(cx, cz)[s];
                        prop_assert_eq!(here.region, region);
                        let mut next = Vec::new();
                        if cx + 1 < field.nx { next.push(c + 1); }
                        if cx > 0 { next.push(c - 1); }
                        if cz + 1 < field.nz { next.push(c + field.nx); }
                        if cz > 0 { next.push(c - field.nx); }
                        for d in next {
                            for (t, there) in field.surfaces(d % field.nx, d / field.nx).iter().enumerate() {
                                if (there.height - here.height).abs() <= config.climb && !seen[d][t] {
                                    seen[d][t] = true;
                                    stack.push((d, t));
                                }
                            }
                        }
                    }
                    prop_assert_eq!(filled, field.regions[region as usize].cells);
                }
            }
        }
    }
}
