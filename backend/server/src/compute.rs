//! Where the per-frame costmaps are computed (`--compute auto|gpu|cpu`): the GPU kernels of
//! `mnav-gpu` when a real GPU was opened, the CPU code otherwise. A GPU that fails or is lost mid-run
//! hands over to the CPU for good, so navigation carries on; the dashboard and the log say so. The
//! built-in simulator's camera is rendered on the same GPU ([`Compute::frame_renderer`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use mnav_core::costmap::{CostSources, CpuMinPlus, MinPlusBackend, WayPixelCostmap};
use mnav_core::{Pixel, Pointmap};
use mnav_gpu::{ComputeBackend, GpuCompute, GpuFrameRenderer};
use mnav_matcher::matching::{DescMap, DescriptorSearch, MatchError, PreparedSearch};
use mnav_sim::render::FrameRenderer;
use mnav_sim::scene::Scene;

/// The compute backend chosen at start-up, with the CPU as the fallback.
#[derive(Debug)]
pub struct Compute {
    gpu: Option<Arc<GpuCompute>>,
    description: String,
    fell_back: AtomicBool,
}

impl Compute {
    /// Resolves `choice` (`Gpu` fails without a real GPU; `Auto` takes the CPU then).
    pub fn start(choice: ComputeBackend) -> anyhow::Result<Self> {
        let resolved = choice.resolve()?;
        tracing::info!("compute: {}", resolved.description);
        Ok(Self {
            gpu: resolved.gpu,
            description: resolved.description,
            fell_back: AtomicBool::new(false),
        })
    }

    /// The GPU while it works.
    fn live_gpu(&self) -> Option<&GpuCompute> {
        self.gpu
            .as_deref()
            .filter(|_| !self.fell_back.load(Ordering::Relaxed))
    }

    /// `gpu` or `cpu`, as the dashboard shows it.
    pub fn backend(&self) -> &'static str {
        if self.live_gpu().is_some() { "gpu" } else { "cpu" }
    }

    /// One line: the adapter, why the CPU, or that the GPU failed.
    pub fn description(&self) -> String {
        if self.gpu.is_some() && self.fell_back.load(Ordering::Relaxed) {
            format!("cpu (the GPU failed; was {})", self.description)
        } else {
            self.description.clone()
        }
    }

    /// Runs `on_gpu`, or `on_cpu` when there is no (working) GPU; the first GPU failure switches to
    /// the CPU for good.
    fn run<T>(
        &self,
        on_gpu: impl FnOnce(&GpuCompute) -> mnav_gpu::Result<T>,
        on_cpu: impl FnOnce() -> T,
    ) -> T {
        if let Some(gpu) = self.live_gpu() {
            match on_gpu(gpu) {
                Ok(v) => return v,
                Err(e) => self.fail(&e),
            }
        }
        on_cpu()
    }

    /// Switches to the CPU for good, saying why once.
    fn fail(&self, e: &dyn std::fmt::Display) {
        if !self.fell_back.swap(true, Ordering::Relaxed) {
            tracing::warn!("GPU compute failed ({e}); continuing on the CPU");
        }
    }

    /// The reciprocal-NN search for MASt3R matching: the GPU's while it works (`None` without a GPU).
    pub fn descriptor_search(self: &Arc<Self>) -> Option<Arc<dyn DescriptorSearch + Send + Sync>> {
        self.live_gpu()?;
        Some(self.clone())
    }
}

impl Compute {
    /// A renderer for the simulator's camera on the GPU, when there is a working one (`None`: the
    /// CPU ray caster). The renderer itself falls back to the CPU if the GPU fails later.
    pub fn frame_renderer(&self, scene: &Scene) -> Option<Box<dyn FrameRenderer>> {
        let gpu = self.gpu.as_ref().filter(|_| self.live_gpu().is_some())?;
        match GpuFrameRenderer::new(gpu.clone(), scene) {
            Ok(renderer) => {
                tracing::info!("simulator camera rendered on the GPU");
                Some(Box::new(renderer))
            }
            Err(e) => {
                tracing::warn!("cannot render the simulator on the GPU ({e}); rendering on the CPU");
                None
            }
        }
    }
}

/// The GPU's look-ups while it works; once it has failed every call errs, and the matcher searches
/// on the CPU (same matches).
impl DescriptorSearch for Compute {
    fn prepare<'a>(&'a self, targets: &DescMap<'a>) -> Result<Box<dyn PreparedSearch + 'a>, MatchError> {
        let gpu = self
            .live_gpu()
            .ok_or_else(|| MatchError::Search("the GPU is no longer in use".into()))?;
        gpu.prepare(targets).inspect_err(|e| self.fail(e))
    }
}

impl MinPlusBackend for Compute {
    fn dense_costmap(&self, pointmap: &Pointmap, sources: &CostSources) -> WayPixelCostmap {
        self.run(
            |g| g.dense_costmap(pointmap, sources),
            || CpuMinPlus.dense_costmap(pointmap, sources),
        )
    }

    fn min_plus_distance_at(&self, pointmap: &Pointmap, pixels: &[Pixel], sources: &CostSources) -> Vec<f32> {
        self.run(
            |g| g.min_plus_distance_at(pointmap, pixels, sources),
            || CpuMinPlus.min_plus_distance_at(pointmap, pixels, sources),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mnav_core::ImageSize;

    #[test]
    fn the_cpu_choice_computes_on_the_cpu() {
        let compute = Compute::start(ComputeBackend::Cpu).unwrap();
        assert_eq!(compute.backend(), "cpu");
        let pm = Pointmap::new(ImageSize::new(2, 1), vec![[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]).unwrap();
        let sources = CostSources::new(&[[0.0, 0.0, 3.0]], &[0.5]);
        let costmap = compute.dense_costmap(&pm, &sources);
        assert_eq!(costmap.costs, vec![2.5, 1.5]);
    }

    #[test]
    fn a_failing_gpu_hands_over_to_the_cpu_for_good() {
        let compute = Compute::start(ComputeBackend::Cpu).unwrap();
        let calls = std::cell::Cell::new(0);
        let v = compute.run(|_| Ok(1), || 2);
        assert_eq!(v, 2, "no GPU: the CPU answers");
        // With a GPU that errs: the CPU answers, and the GPU is not tried again.
        let Ok(gpu) = GpuCompute::new(mnav_gpu::AdapterChoice::Software) else {
            return;
        };
        let with_gpu = Compute {
            gpu: Some(Arc::new(gpu)),
            description: "gpu: software".into(),
            fell_back: AtomicBool::new(false),
        };
        assert_eq!(with_gpu.backend(), "gpu");
        let failing = |_: &GpuCompute| -> mnav_gpu::Result<i32> {
            calls.set(calls.get() + 1);
            Err(mnav_gpu::GpuError::Lost("test".into()))
        };
        assert_eq!(with_gpu.run(failing, || 7), 7);
        assert_eq!(with_gpu.run(failing, || 8), 8);
        assert_eq!(calls.get(), 1);
        assert_eq!(with_gpu.backend(), "cpu");
        assert!(with_gpu.description().contains("the GPU failed"));
    }

    #[test]
    fn a_gpu_serves_matching_and_the_simulator_camera_until_it_fails() {
        use mnav_matcher::matching::{
            MatchOptions, fast_reciprocal_nns, fast_reciprocal_nns_with, synthetic_descriptors,
        };
        let cpu = Arc::new(Compute::start(ComputeBackend::Cpu).unwrap());
        let scene = "procedural:4:small"
            .parse::<mnav_sim::SceneSource>()
            .unwrap()
            .build()
            .unwrap();
        assert!(cpu.descriptor_search().is_none());
        assert!(cpu.frame_renderer(&scene).is_none());
        // CI has a software adapter (.ci/run installs Mesa's); the server itself never picks one.
        let Ok(gpu) = GpuCompute::new(mnav_gpu::AdapterChoice::Software) else {
            return;
        };
        let compute = Arc::new(Compute {
            gpu: Some(Arc::new(gpu)),
            description: "gpu: software".into(),
            fell_back: AtomicBool::new(false),
        });
        let (h, w, d) = (12, 16, 24);
        let a = synthetic_descriptors(h, w, d, 0.0, 1);
        let b = synthetic_descriptors(h, w, d, 2.0, 2);
        let (m1, m2) = (
            DescMap::new(h, w, d, &a).unwrap(),
            DescMap::new(h, w, d, &b).unwrap(),
        );
        let options = MatchOptions::default();
        let want = fast_reciprocal_nns(&m1, &m2, &options).unwrap();
        let search = compute.descriptor_search().expect("a search while the GPU works");
        let got = fast_reciprocal_nns_with(&m1, &m2, &options, search.as_ref()).unwrap();
        assert_eq!((got.idx1, got.idx2), (want.idx1, want.idx2));
        let mut renderer = compute.frame_renderer(&scene).expect("a GPU renderer");
        assert_eq!(renderer.backend(), "gpu");
        let pose = mnav_sim::route::default_start(&scene, &mnav_sim::robot::RobotSpec::default()).unwrap();
        let camera = mnav_sim::render::CameraSpec::default();
        let (mut on_gpu, mut on_cpu) = (Default::default(), Default::default());
        renderer.render_frame(&scene, &camera, &pose, &mut on_gpu);
        mnav_sim::render::Renderer::new().render(&scene, &camera, &pose, &mut on_cpu);
        assert_eq!(on_gpu.instance, on_cpu.instance);

        // After a failure: no GPU search or renderer is handed out, and the old search errs, so the
        // matcher uses the CPU.
        compute.fail(&"test");
        assert!(compute.descriptor_search().is_none());
        assert!(compute.frame_renderer(&scene).is_none());
        assert!(fast_reciprocal_nns_with(&m1, &m2, &options, search.as_ref()).is_err());
    }
}
