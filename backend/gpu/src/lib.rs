//! The per-frame arithmetic of MASt3R-Nav as WGSL compute shaders on `wgpu`, with the CPU code of the
//! other crates as the reference and the fallback. The modules:
//!
//! - `device`: [`GpuCompute`], one device and its pipelines, with the buffer, dispatch and read-back
//!   helpers the kernels share. [`GpuCompute::new`] takes an [`AdapterChoice`]: `Auto` accepts only a
//!   real GPU (a software rasteriser such as lavapipe is slower than our CPU code), `Software` asks
//!   for exactly such an adapter (how CI tests the shaders).
//! - `min_plus`: [`GpuCompute::min_plus`], `min_m (‖u − m‖ + c_m)` for query points, the operation
//!   behind the dense WayPixel costmap (Eq. 5, [`GpuCompute::dense_costmap`]) and the bridging costs
//!   (Eq. 3, [`GpuCompute::min_plus_distance_at`]); same answers as `mnav_core::costmap` within float
//!   rounding.
//! - `nearest`: [`GpuCompute::nearest_by_dot`], the maximum-dot-product look-ups of fast reciprocal
//!   nearest neighbours; `search` offers them as a [`mnav_matcher::matching::DescriptorSearch`]
//!   ([`GpuDescriptorSearch`]) so that `fast_reciprocal_nns_with` runs its rounds on the GPU with
//!   identical matches.
//! - `nn`: [`GpuNn`], the transformer's kernels MASt3R is built of (matrix products, layer norm,
//!   GELU, attention with RoPE2D fused) on tensors resident on the device ([`GpuTensor`]), held to
//!   `mnav_matcher::kernels`; `mast3r`: [`mast3r::GpuEncoder`], MASt3R's encoder built of them
//!   (the decoders and heads are still to come, issue 25).
//! - `render`: [`GpuSceneRenderer`], the simulator's camera (RGB, metric depth, instance ids) as an
//!   offscreen render pipeline over the same scene data as `mnav_sim::render::Renderer`; depth within
//!   float rounding of the CPU ray caster and the same instance ids.
//! - `backend`: [`ComputeBackend`], the start-up choice `auto | gpu | cpu`, and
//!   [`ComputeBackend::resolve`], which says what was picked and why.
//! - `error`: [`GpuError`]. A lost device (driver reset, unplugged GPU) or any wgpu error makes every
//!   later call return [`GpuError::Lost`] / [`GpuError::Wgpu`]; callers switch to the CPU path
//!   ([`GpuCompute::is_lost`]).
//!
//! ```no_run
//! use mnav_gpu::{AdapterChoice, GpuCompute};
//! # fn main() -> Result<(), mnav_gpu::GpuError> {
//! let gpu = GpuCompute::new(AdapterChoice::Auto)?;
//! let costs = gpu.min_plus(&[[0.0, 0.0, 1.0, 1.0]], &[[0.0, 0.0, 3.0, 0.5]])?;
//! assert_eq!(costs, vec![2.5]);
//! # Ok(())
//! # }
//! ```

mod backend;
mod device;
mod error;
pub mod mast3r;
mod min_plus;
mod nearest;
pub mod nn;
mod render;
mod search;

pub use backend::{ComputeBackend, ResolvedCompute};
pub use device::{AdapterChoice, AdapterSummary, GpuCompute};
pub use error::{GpuError, Result};
pub use nearest::{MAX_DIM, UploadedTargets};
pub use nn::{GpuNn, GpuTensor};
pub use render::{GpuFrameRenderer, GpuSceneRenderer};
pub use search::GpuDescriptorSearch;
