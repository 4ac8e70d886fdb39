//! The search kernel (`shaders/nearest_dot.wgsl`): for each query descriptor, the target row with the
//! largest dot product, the look-up of fast reciprocal nearest neighbours (`search.rs` offers it as a
//! `DescriptorSearch`).

use crate::{GpuCompute, GpuError, Result};

/// Workgroup size of the search shader.
const NEAREST_GROUP: u32 = 64;
/// Largest descriptor dimension the search shader holds per invocation.
pub const MAX_DIM: usize = 32;
/// Floats per descriptor as the search shader reads them (zero-padded).
const PADDED_DIM: usize = MAX_DIM;

impl GpuCompute {
    /// For each query (`dim` floats each), the index of the target row with the largest dot product,
    /// the smallest index on ties.
    pub fn nearest_by_dot(&self, targets: &[f32], queries: &[f32], dim: usize) -> Result<Vec<usize>> {
        let targets = self.upload_targets(targets, dim)?;
        self.nearest_in(&targets, queries)
    }

    /// Targets kept on the device for many look-ups.
    pub fn upload_targets(&self, targets: &[f32], dim: usize) -> Result<UploadedTargets> {
        if dim == 0 || dim > MAX_DIM || !targets.len().is_multiple_of(dim) {
            return Err(GpuError::Input(format!(
                "descriptor dimension {dim} (at most {MAX_DIM}) does not divide {} floats",
                targets.len()
            )));
        }
        if targets.is_empty() {
            return Err(GpuError::Input("no targets to search".into()));
        }
        Ok(UploadedTargets {
            buffer: self.storage("targets", bytemuck::cast_slice(&padded(targets, dim)))?,
            count: targets.len() / dim,
            dim,
        })
    }

    /// [`Self::nearest_by_dot`] against uploaded targets.
    pub fn nearest_in(&self, targets: &UploadedTargets, queries: &[f32]) -> Result<Vec<usize>> {
        let dim = targets.dim;
        if !queries.len().is_multiple_of(dim) {
            return Err(GpuError::Input(format!(
                "{} query floats are not a multiple of the dimension {dim}",
                queries.len()
            )));
        }
        let nq = queries.len() / dim;
        if nq == 0 {
            return Ok(Vec::new());
        }
        let q = self.storage("queries", bytemuck::cast_slice(&padded(queries, dim)))?;
        let out = self.run(
            &self.nearest,
            (nq, targets.count),
            NEAREST_GROUP,
            [&q, &targets.buffer],
            8 * nq as u64,
        )?;
        // State per query: (value bits, index).
        Ok(bytemuck::cast_slice::<u8, u32>(&out)
            .chunks_exact(2)
            .map(|s| s[1] as usize)
            .collect())
    }
}

/// Descriptor targets resident on the device ([`GpuCompute::upload_targets`]).
#[derive(Debug)]
pub struct UploadedTargets {
    buffer: wgpu::Buffer,
    count: usize,
    dim: usize,
}

/// Rows of `dim` floats zero-padded to [`PADDED_DIM`].
fn padded(rows: &[f32], dim: usize) -> Vec<f32> {
    let mut out = vec![0f32; rows.len() / dim * PADDED_DIM];
    for (dst, src) in out.chunks_exact_mut(PADDED_DIM).zip(rows.chunks_exact(dim)) {
        dst[..dim].copy_from_slice(src);
    }
    out
}
