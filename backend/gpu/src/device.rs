//! Opening a device: the adapter choice ([`AdapterChoice`]), the device with its error and loss
//! tracking, the compute pipelines, and the buffer, dispatch and read-back helpers every kernel
//! uses ([`GpuCompute`]'s kernels are in `min_plus.rs`, `nearest.rs` and `render.rs`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use crate::{GpuError, Result};

/// Which adapter [`GpuCompute::new`] opens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A real GPU (discrete, integrated or virtual), the first wgpu lists; never a software one.
    Auto,
    /// A software adapter (Mesa's lavapipe or llvmpipe): correct and slow, for tests.
    Software,
}

impl std::str::FromStr for AdapterChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "software" => Ok(Self::Software),
            _ => Err(format!("unknown adapter {s:?} (expected auto or software)")),
        }
    }
}

/// The adapter a [`GpuCompute`] runs on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AdapterSummary {
    /// The driver's name for it.
    pub name: String,
    /// `DiscreteGpu`, `IntegratedGpu`, `Cpu`, …
    pub device_type: String,
    /// `Vulkan`, `Gl`, …
    pub backend: String,
    /// A software rasteriser (no GPU).
    pub software: bool,
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}, {})", self.name, self.device_type, self.backend)
    }
}

fn summary(info: &wgpu::AdapterInfo) -> AdapterSummary {
    AdapterSummary {
        name: info.name.clone(),
        device_type: format!("{:?}", info.device_type),
        backend: format!("{:?}", info.backend),
        software: info.device_type == wgpu::DeviceType::Cpu,
    }
}

/// One GPU device with the MASt3R-Nav kernels.
pub struct GpuCompute {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    adapter: AdapterSummary,
    pub(crate) min_plus: wgpu::ComputePipeline,
    pub(crate) nearest: wgpu::ComputePipeline,
    lost: Arc<AtomicBool>,
    error: Arc<Mutex<Option<String>>>,
    pub(crate) max_binding: u64,
    pub(crate) max_storage_buffers: u32,
    /// The device has `shader-f16`.
    pub(crate) shader_f16: bool,
}

impl std::fmt::Debug for GpuCompute {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuCompute")
            .field("adapter", &self.adapter)
            .finish_non_exhaustive()
    }
}

/// Workgroups per dispatch row (the WebGPU minimum of the per-dimension limit).
const MAX_GROUPS_X: u32 = 65_535;
/// Sources or targets per dispatch: Mesa's software rasterisers (lavapipe, llvmpipe) end any shader
/// loop after 65,535 iterations, silently, so each dispatch folds one chunk into a running result.
const CHUNK: usize = 16_384;

impl GpuCompute {
    /// Opens an adapter of the given kind and builds the pipelines.
    pub fn new(choice: AdapterChoice) -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN
                | wgpu::Backends::GL
                | wgpu::Backends::METAL
                | wgpu::Backends::DX12,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapters =
            pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN | wgpu::Backends::GL));
        let present = adapters
            .iter()
            .map(|a| summary(&a.get_info()).to_string())
            .collect::<Vec<_>>();
        let rank = |a: &wgpu::Adapter| -> Option<u8> {
            let info = a.get_info();
            // Vulkan before GL for the same kind of device.
            let api = u8::from(info.backend != wgpu::Backend::Vulkan);
            match (choice, info.device_type) {
                (AdapterChoice::Auto, wgpu::DeviceType::DiscreteGpu) => Some(api),
                (AdapterChoice::Auto, wgpu::DeviceType::IntegratedGpu) => Some(2 + api),
                (AdapterChoice::Auto, wgpu::DeviceType::VirtualGpu) => Some(4 + api),
                (AdapterChoice::Software, wgpu::DeviceType::Cpu) => Some(api),
                _ => None,
            }
        };
        let adapter = adapters
            .into_iter()
            .filter_map(|a| rank(&a).map(|r| (r, a)))
            .min_by_key(|(r, _)| *r)
            .map(|(_, a)| a)
            .ok_or_else(|| GpuError::NoAdapter {
                wanted: match choice {
                    AdapterChoice::Auto => "real GPU",
                    AdapterChoice::Software => "software",
                },
                present: if present.is_empty() {
                    "none".into()
                } else {
                    present.join("; ")
                },
            })?;
        let info = summary(&adapter.get_info());
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("mnav-gpu"),
            required_limits: wgpu::Limits {
                max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
                max_buffer_size: limits.max_buffer_size,
                // The attention kernel binds 8 (q, k, v, four RoPE tables, the output).
                max_storage_buffers_per_shader_stage: limits.max_storage_buffers_per_shader_stage,
                ..wgpu::Limits::downlevel_defaults()
            },
            // f16 storage where the adapter has it (MASt3R's weights on the GPU, `crate::nn`).
            required_features: adapter.features() & wgpu::Features::SHADER_F16,
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device(e.to_string()))?;
        let lost = Arc::new(AtomicBool::new(false));
        let error = Arc::new(Mutex::new(None::<String>));
        {
            let lost = lost.clone();
            let error = error.clone();
            device.set_device_lost_callback(move |reason, message| {
                lost.store(true, Ordering::SeqCst);
                if let Ok(mut e) = error.lock() {
                    e.get_or_insert(format!("{reason:?}: {message}"));
                }
            });
        }
        {
            let error = error.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                if let Ok(mut slot) = error.lock() {
                    slot.get_or_insert(e.to_string());
                }
            }));
        }
        let pipeline = |label: &str, source: &str| compute_pipeline(&device, label, source);
        let min_plus = pipeline("min_plus", include_str!("shaders/min_plus.wgsl"));
        let nearest = pipeline("nearest_dot", include_str!("shaders/nearest_dot.wgsl"));
        tracing::info!("GPU compute on {info}");
        let gpu = Self {
            device,
            queue,
            adapter: info,
            min_plus,
            nearest,
            lost,
            error,
            max_binding: limits.max_storage_buffer_binding_size,
            max_storage_buffers: limits.max_storage_buffers_per_shader_stage,
            shader_f16: adapter.features().contains(wgpu::Features::SHADER_F16),
        };
        gpu.check()?;
        Ok(gpu)
    }

    /// Whether the device stores and reads f16 (`shader-f16`).
    pub fn has_f16(&self) -> bool {
        self.shader_f16
    }

    /// The adapter in use.
    pub fn adapter(&self) -> &AdapterSummary {
        &self.adapter
    }

    /// The device was lost (or failed): every call errs from now on; use the CPU path.
    pub fn is_lost(&self) -> bool {
        self.check().is_err()
    }

    pub(crate) fn check(&self) -> Result<()> {
        if self.lost.load(Ordering::SeqCst) {
            let why = self.error.lock().ok().and_then(|e| e.clone()).unwrap_or_default();
            return Err(GpuError::Lost(why));
        }
        match self.error.lock() {
            Ok(e) => match e.as_ref() {
                Some(msg) => Err(GpuError::Wgpu(msg.clone())),
                None => Ok(()),
            },
            Err(_) => Err(GpuError::Wgpu("error state poisoned".into())),
        }
    }

    pub(crate) fn storage(&self, label: &str, bytes: &[u8]) -> Result<wgpu::Buffer> {
        self.buffer(label, bytes, wgpu::BufferUsages::STORAGE)
    }

    /// A buffer holding `bytes`; storage buffers are checked against the adapter's binding limit.
    pub(crate) fn buffer(
        &self,
        label: &str,
        bytes: &[u8],
        usage: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer> {
        self.check_binding(label, bytes.len() as u64, usage)?;
        // Zero-length bindings are invalid: keep at least one element.
        let data: &[u8] = if bytes.is_empty() { &[0u8; 16] } else { bytes };
        Ok(self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: data,
            usage,
        }))
    }

    /// A zeroed buffer of `size` bytes (wgpu clears new buffers: nothing is sent from the host).
    pub(crate) fn zeroed(&self, label: &str, size: u64, usage: wgpu::BufferUsages) -> Result<wgpu::Buffer> {
        self.check_binding(label, size, usage)?;
        Ok(self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            // Zero-length bindings are invalid: keep at least one element.
            size: size.max(16),
            usage,
            mapped_at_creation: false,
        }))
    }

    /// Storage buffers must fit the adapter's binding limit.
    fn check_binding(&self, label: &str, size: u64, usage: wgpu::BufferUsages) -> Result<()> {
        if usage.contains(wgpu::BufferUsages::STORAGE) && size > self.max_binding {
            return Err(GpuError::Input(format!(
                "{label}: {size} bytes exceed the adapter's {} byte storage binding limit",
                self.max_binding
            )));
        }
        Ok(())
    }

    /// Dispatch grid for `n` invocations in groups of `group`: (x groups, y groups, invocations per
    /// row).
    fn grid(n: usize, group: u32) -> Result<(u32, u32, u32)> {
        let groups = u32::try_from(n.div_ceil(group as usize))
            .map_err(|_| GpuError::Input(format!("{n} invocations are too many for one dispatch")))?;
        let x = groups.clamp(1, MAX_GROUPS_X);
        let y = groups.div_ceil(x).max(1);
        Ok((x, y, x * group))
    }

    /// Runs `pipeline` for `queries` invocations once per chunk of `items` sources / targets, with
    /// bindings 0..=3 (uniform `[queries, first, count, row]`, two inputs, a state buffer of
    /// `out_bytes` that each dispatch folds its chunk into), and reads the state back.
    pub(crate) fn run(
        &self,
        pipeline: &wgpu::ComputePipeline,
        (queries, items): (usize, usize),
        group: u32,
        inputs: [&wgpu::Buffer; 2],
        out_bytes: u64,
    ) -> Result<Vec<u8>> {
        self.check()?;
        let (gx, gy, row) = Self::grid(queries, group)?;
        let count = |n: usize| u32::try_from(n).map_err(|_| GpuError::Input(format!("too many items: {n}")));
        let queries = count(queries)?;
        // At least one dispatch, so that an empty source set still writes its +inf answers.
        let chunks: Vec<[u32; 4]> = (0..items.max(1))
            .step_by(CHUNK)
            .map(|first| {
                Ok([
                    queries,
                    count(first)?,
                    count(CHUNK.min(items - first.min(items)))?,
                    row,
                ])
            })
            .collect::<Result<_>>()?;
        let size = out_bytes.max(4);
        let output = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("output"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = pipeline.get_bind_group_layout(0);
        let binds: Vec<wgpu::BindGroup> = chunks
            .iter()
            .map(|params| {
                let uniform = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("params"),
                    contents: bytemuck::cast_slice(params),
                    usage: wgpu::BufferUsages::UNIFORM,
                });
                self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: None,
                    layout: &layout,
                    entries: &[
                        wgpu::BindGroupEntry {
                            binding: 0,
                            resource: uniform.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 1,
                            resource: inputs[0].as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 2,
                            resource: inputs[1].as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 3,
                            resource: output.as_entire_binding(),
                        },
                    ],
                })
            })
            .collect();
        let mut encoder = self.device.create_command_encoder(&Default::default());
        {
            // Dispatches in one pass run in order, each seeing the state the previous one wrote.
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(pipeline);
            for bind in &binds {
                pass.set_bind_group(0, bind, &[]);
                pass.dispatch_workgroups(gx, gy, 1);
            }
        }
        encoder.copy_buffer_to_buffer(&output, 0, &readback, 0, size);
        let bytes = self.submit_and_read(encoder, &readback)?;
        Ok(bytes[..out_bytes as usize].to_vec())
    }

    /// Submits `encoder`, waits for it, and returns the bytes of `readback` (a `MAP_READ` buffer the
    /// commands copied into).
    pub(crate) fn submit_and_read(
        &self,
        encoder: wgpu::CommandEncoder,
        readback: &wgpu::Buffer,
    ) -> Result<Vec<u8>> {
        self.queue.submit([encoder.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        readback.map_async(wgpu::MapMode::Read, .., move |r| {
            // The receiver waits below; a send can only fail if it gave up.
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: None,
            })
            .map_err(|e| GpuError::Lost(e.to_string()))?;
        rx.recv()
            .map_err(|_| GpuError::Lost("the read-back never completed".into()))?
            .map_err(|e| GpuError::Wgpu(e.to_string()))?;
        self.check()?;
        let bytes = readback
            .get_mapped_range(..)
            .map_err(|e| GpuError::Wgpu(e.to_string()))?
            .to_vec();
        readback.unmap();
        Ok(bytes)
    }
}

/// A compute pipeline of the WGSL `source`'s `main`, its bind group layout derived from the shader.
pub(crate) fn compute_pipeline(device: &wgpu::Device, label: &str, source: &str) -> wgpu::ComputePipeline {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    })
}
