//! The GPU look-ups as a [`DescriptorSearch`] for `mnav_matcher::fast_reciprocal_nns_with`.

use mnav_matcher::matching::{DescMap, DescriptorSearch, MatchError, PreparedSearch};

use crate::{GpuCompute, UploadedTargets};

/// Reciprocal-NN look-ups on a [`GpuCompute`]: each map's descriptors are uploaded once per match.
#[derive(Debug, Clone, Copy)]
pub struct GpuDescriptorSearch<'g> {
    /// The device.
    pub gpu: &'g GpuCompute,
}

struct Prepared<'g> {
    gpu: &'g GpuCompute,
    targets: UploadedTargets,
}

impl DescriptorSearch for GpuDescriptorSearch<'_> {
    fn prepare<'a>(&'a self, targets: &DescMap<'a>) -> Result<Box<dyn PreparedSearch + 'a>, MatchError> {
        self.gpu.prepare(targets)
    }
}

/// The device itself as a search (what an owner of a `GpuCompute`, such as a server, hands out).
impl DescriptorSearch for GpuCompute {
    fn prepare<'a>(&'a self, targets: &DescMap<'a>) -> Result<Box<dyn PreparedSearch + 'a>, MatchError> {
        let uploaded = self
            .upload_targets(targets.data, targets.dim)
            .map_err(|e| MatchError::Search(e.to_string()))?;
        Ok(Box::new(Prepared {
            gpu: self,
            targets: uploaded,
        }))
    }
}

impl PreparedSearch for Prepared<'_> {
    fn nearest(&self, queries: &[f32]) -> Result<Vec<usize>, MatchError> {
        self.gpu
            .nearest_in(&self.targets, queries)
            .map_err(|e| MatchError::Search(e.to_string()))
    }
}
