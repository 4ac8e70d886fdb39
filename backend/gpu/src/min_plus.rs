//! The min-plus kernel (`shaders/min_plus.wgsl`): `min_m (‖u − m‖ + c_m)` for query points, behind
//! the dense WayPixel costmap (Eq. 5) and the bridging costs (Eq. 3); the same answers as
//! `mnav_core::costmap` within float rounding.

use mnav_core::costmap::{CostSources, WayPixelCostmap};
use mnav_core::{Pixel, Pointmap};

use crate::{GpuCompute, Result};

/// Workgroup size of the min-plus shader.
const MIN_PLUS_GROUP: u32 = 256;

impl GpuCompute {
    /// `min over sources (‖q.xyz − s.xyz‖ + s.w)` for each query with `q.w = 1` (`+inf` for
    /// `q.w = 0` and when there are no sources).
    pub fn min_plus(&self, queries: &[[f32; 4]], sources: &[[f32; 4]]) -> Result<Vec<f32>> {
        if queries.is_empty() {
            return Ok(Vec::new());
        }
        let q = self.storage("queries", bytemuck::cast_slice(queries))?;
        let s = self.storage("sources", bytemuck::cast_slice(sources))?;
        let out = self.run(
            &self.min_plus,
            (queries.len(), sources.len()),
            MIN_PLUS_GROUP,
            [&q, &s],
            4 * queries.len() as u64,
        )?;
        Ok(bytemuck::cast_slice::<u8, f32>(&out).to_vec())
    }

    /// The dense WayPixel costmap of `pointmap` from `sources` (Eq. 5), as
    /// [`mnav_core::costmap::dense_costmap`] computes it.
    pub fn dense_costmap(&self, pointmap: &Pointmap, sources: &CostSources) -> Result<WayPixelCostmap> {
        let queries: Vec<[f32; 4]> = pointmap.points().iter().map(|p| query_point(Some(p))).collect();
        Ok(WayPixelCostmap {
            size: pointmap.size(),
            costs: self.min_plus(&queries, &source_points(sources))?,
        })
    }

    /// `min_m (D3D(u, m) + c_m)` at chosen pixels (Eq. 3), as
    /// [`mnav_core::costmap::min_plus_distance_at`] computes it.
    pub fn min_plus_distance_at(
        &self,
        pointmap: &Pointmap,
        pixels: &[Pixel],
        sources: &CostSources,
    ) -> Result<Vec<f32>> {
        let queries: Vec<[f32; 4]> = pixels
            .iter()
            .map(|&px| query_point(pointmap.get(px).as_ref()))
            .collect();
        self.min_plus(&queries, &source_points(sources))
    }
}

fn query_point(p: Option<&[f32; 3]>) -> [f32; 4] {
    match p {
        Some(p) if mnav_core::geometry::is_valid_point(p) => [p[0], p[1], p[2], 1.0],
        _ => [0.0, 0.0, 0.0, 0.0],
    }
}

fn source_points(sources: &CostSources) -> Vec<[f32; 4]> {
    (0..sources.len())
        .map(|i| {
            let (p, c) = sources.source(i);
            [p[0], p[1], p[2], c]
        })
        .collect()
}
