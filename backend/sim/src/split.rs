//! Object instances for a mesh without groups: its triangles split by material and by connected
//! component (vertices welded by position, since exports repeat a vertex per face), pieces too
//! small to be an object merged into the nearest piece, and each piece's category read from its
//! material's name or, failing that, from its shape (walls, floors and ceilings stay structure).
//!
//! Pure: no I/O.

use std::collections::HashMap;

use mnav_core::union_find::UnionFind;

use crate::mesh::category_from_name;
use crate::scene::Category;

/// Vertices closer than this (metres) are one.
pub const WELD: f32 = 1e-3;
/// A piece whose bounding box has a diagonal under this (metres) is merged into its neighbour.
pub const TINY: f32 = 0.1;

/// One instance found by [`split_instances`].
#[derive(Debug, Clone, PartialEq)]
pub struct Piece {
    pub name: String,
    pub category: Category,
    pub min: [f32; 3],
    pub max: [f32; 3],
}

/// What a piece's shape says it is, when its material's name says nothing: flat and wide is a
/// floor (or ceiling, which is structure too), tall and mostly vertical and either thin or wide
/// is a wall.
fn category_from_shape(extent: [f32; 3], flat_share: f32, vertical_share: f32) -> Category {
    let wide = extent[0].max(extent[2]);
    let narrow = extent[0].min(extent[2]);
    if flat_share >= 0.8 && extent[1] <= 0.3 && narrow >= 1.5 {
        Category::Floor
    } else if vertical_share >= 0.8 && extent[1] >= 1.8 && (narrow <= 0.35 || wide >= 4.0) {
        Category::Wall
    } else {
        Category::Other
    }
}

/// Splits `triangles` (world frame, y up, metres) into pieces; returns each triangle's piece and
/// the pieces. `materials[i]` indexes `material_names` (`u32::MAX`: none).
pub fn split_instances(
    triangles: &[[[f32; 3]; 3]],
    materials: &[u32],
    material_names: &[String],
) -> (Vec<u32>, Vec<Piece>) {
    let n = triangles.len();
    let mut sets = UnionFind::new(n);
    let mut first: HashMap<(i64, i64, i64, u32), u32> = HashMap::with_capacity(n * 2);
    let key = |p: [f32; 3], m: u32| {
        let q = |v: f32| (v / WELD).round() as i64;
        (q(p[0]), q(p[1]), q(p[2]), m)
    };
    for (i, t) in triangles.iter().enumerate() {
        let m = materials.get(i).copied().unwrap_or(u32::MAX);
        for p in t {
            match first.entry(key(*p, m)) {
                std::collections::hash_map::Entry::Occupied(e) => {
                    sets.union(*e.get(), i as u32);
                }
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert(i as u32);
                }
            }
        }
    }
    // Components in order of first triangle.
    let mut component = vec![u32::MAX; n];
    let mut id_of_root: HashMap<u32, u32> = HashMap::new();
    let mut boxes: Vec<([f32; 3], [f32; 3])> = Vec::new();
    let mut material_of: Vec<u32> = Vec::new();
    for i in 0..n {
        let root = sets.find(i as u32);
        let next = id_of_root.len() as u32;
        let id = *id_of_root.entry(root).or_insert(next);
        if id as usize == boxes.len() {
            boxes.push(([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]));
            material_of.push(materials.get(i).copied().unwrap_or(u32::MAX));
        }
        component[i] = id;
        let b = &mut boxes[id as usize];
        for p in &triangles[i] {
            for k in 0..3 {
                b.0[k] = b.0[k].min(p[k]);
                b.1[k] = b.1[k].max(p[k]);
            }
        }
    }
    // Tiny pieces join the nearest piece that is not tiny (by bounding-box distance).
    let diagonal = |b: &([f32; 3], [f32; 3])| (0..3).map(|k| (b.1[k] - b.0[k]).powi(2)).sum::<f32>().sqrt();
    let big: Vec<usize> = (0..boxes.len())
        .filter(|&c| diagonal(&boxes[c]) >= TINY)
        .collect();
    let mut target: Vec<usize> = (0..boxes.len()).collect();
    if !big.is_empty() {
        for c in 0..boxes.len() {
            if diagonal(&boxes[c]) >= TINY {
                continue;
            }
            let gap = |o: usize| {
                (0..3)
                    .map(|k| {
                        (boxes[o].0[k] - boxes[c].1[k])
                            .max(boxes[c].0[k] - boxes[o].1[k])
                            .max(0.0)
                            .powi(2)
                    })
                    .sum::<f32>()
            };
            target[c] = big
                .iter()
                .copied()
                .min_by(|&a, &b| gap(a).total_cmp(&gap(b)))
                .unwrap_or(c);
        }
    }
    // Renumber the kept pieces and gather their shape.
    let mut piece_of_component = vec![u32::MAX; boxes.len()];
    let mut pieces: Vec<Piece> = Vec::new();
    let mut shares: Vec<[f32; 3]> = Vec::new(); // flat area, vertical area, total area
    let mut piece = vec![0u32; n];
    for i in 0..n {
        let c = target[component[i] as usize];
        if piece_of_component[c] == u32::MAX {
            piece_of_component[c] = pieces.len() as u32;
            let m = material_of[c];
            let material = material_names.get(m as usize).map_or("", String::as_str);
            pieces.push(Piece {
                name: if material.is_empty() {
                    format!("piece {}", pieces.len())
                } else {
                    format!("{material} {}", pieces.len())
                },
                category: category_from_name(material),
                min: [f32::INFINITY; 3],
                max: [f32::NEG_INFINITY; 3],
            });
            shares.push([0.0; 3]);
        }
        let p = piece_of_component[c];
        piece[i] = p;
        let t = &triangles[i];
        let nrm = crate::mesh::triangle_normal(t);
        let area = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
        let s = &mut shares[p as usize];
        if area > 0.0 {
            let up = nrm[1].abs() / area;
            if up >= 30f32.to_radians().cos() {
                s[0] += area;
            } else if up <= 30f32.to_radians().sin() {
                s[1] += area;
            }
            s[2] += area;
        }
        let pc = &mut pieces[p as usize];
        for q in t {
            for k in 0..3 {
                pc.min[k] = pc.min[k].min(q[k]);
                pc.max[k] = pc.max[k].max(q[k]);
            }
        }
    }
    for (pc, s) in pieces.iter_mut().zip(&shares) {
        if pc.category == Category::Other {
            let extent = [0, 1, 2].map(|k| pc.max[k] - pc.min[k]);
            let total = s[2].max(f32::MIN_POSITIVE);
            pc.category = category_from_shape(extent, s[0] / total, s[1] / total);
        }
    }
    (piece, pieces)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A closed box as 12 triangles, each face's vertices repeated (as exports write them).
    fn cuboid(lo: [f32; 3], hi: [f32; 3]) -> Vec<[[f32; 3]; 3]> {
        let c = |i: usize| {
            [
                if i & 1 == 0 { lo[0] } else { hi[0] },
                if i & 2 == 0 { lo[1] } else { hi[1] },
                if i & 4 == 0 { lo[2] } else { hi[2] },
            ]
        };
        let faces = [
            [0, 1, 3, 2],
            [4, 6, 7, 5],
            [0, 4, 5, 1],
            [2, 3, 7, 6],
            [0, 2, 6, 4],
            [1, 5, 7, 3],
        ];
        faces
            .iter()
            .flat_map(|f| [[c(f[0]), c(f[1]), c(f[2])], [c(f[0]), c(f[2]), c(f[3])]])
            .collect()
    }

    #[test]
    fn boxes_become_pieces_by_component_and_material_and_crumbs_join_a_neighbour() {
        let names: Vec<String> = ["", "oak", "concrete"].map(String::from).to_vec();
        let mut tris = Vec::new();
        let mut mats = Vec::new();
        let mut add = |t: Vec<[[f32; 3]; 3]>, m: u32| {
            mats.extend(std::iter::repeat_n(m, t.len()));
            tris.extend(t);
        };
        // A floor slab (its own material: same-material corners would weld it to the wall).
        add(cuboid([0.0, -0.2, 0.0], [8.0, 0.0, 6.0]), 2);
        add(cuboid([0.0, 0.0, 0.0], [8.0, 2.5, 0.12]), 0); // wall
        add(cuboid([1.0, 0.0, 1.0], [2.0, 0.75, 2.0]), 1); // table (oak)
        add(cuboid([2.0, 0.0, 1.0], [2.5, 0.9, 1.5]), 0); // a chair touching the table: other material
        add(cuboid([1.5, 0.75, 1.5], [1.52, 0.77, 1.52]), 0); // a crumb on the table
        let (piece, pieces) = split_instances(&tris, &mats, &names);
        assert_eq!(pieces.len(), 4, "{pieces:?}");
        let cats: Vec<Category> = pieces.iter().map(|p| p.category).collect();
        assert_eq!(
            cats,
            [Category::Floor, Category::Wall, Category::Other, Category::Other]
        );
        assert!(pieces[2].name.starts_with("oak"));
        // The crumb (last 12 triangles) joined the table, the nearest piece.
        assert!(piece[piece.len() - 12..].iter().all(|&p| p == 2));
        assert_eq!(piece[..12], [0; 12]);
    }

    #[test]
    fn material_names_give_categories() {
        let names = vec!["Chair_Fabric".to_string()];
        let tris = cuboid([0.0; 3], [0.5, 0.9, 0.5]);
        let (_, pieces) = split_instances(&tris, &vec![0; tris.len()], &names);
        assert_eq!(pieces[0].category, Category::Chair);
    }
}
