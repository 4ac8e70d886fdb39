//! The start-up choice of where per-frame compute runs ([`ComputeBackend`]: `auto | gpu | cpu`) and
//! what [`ComputeBackend::resolve`] made of it.

use std::sync::Arc;

use crate::{AdapterChoice, GpuCompute, Result};

/// The start-up choice of where per-frame compute runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ComputeBackend {
    /// A real GPU if there is one, else the CPU.
    #[default]
    Auto,
    /// A real GPU, or an error.
    Gpu,
    /// The CPU.
    Cpu,
}

impl std::str::FromStr for ComputeBackend {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            _ => Err(format!(
                "unknown compute backend {s:?} (expected auto, gpu or cpu)"
            )),
        }
    }
}

/// What [`ComputeBackend::resolve`] picked.
#[derive(Debug)]
pub struct ResolvedCompute {
    /// The GPU, when one is used.
    pub gpu: Option<Arc<GpuCompute>>,
    /// One line for logs and the dashboard: the adapter, or why the CPU.
    pub description: String,
}

impl ComputeBackend {
    /// Opens the GPU this choice asks for. `Auto` falls back to the CPU (saying why); `Gpu` fails
    /// without a real GPU.
    pub fn resolve(self) -> Result<ResolvedCompute> {
        match self {
            Self::Cpu => Ok(ResolvedCompute {
                gpu: None,
                description: "cpu (chosen)".into(),
            }),
            Self::Gpu => {
                let gpu = GpuCompute::new(AdapterChoice::Auto)?;
                Ok(ResolvedCompute {
                    description: format!("gpu: {}", gpu.adapter()),
                    gpu: Some(Arc::new(gpu)),
                })
            }
            Self::Auto => match GpuCompute::new(AdapterChoice::Auto) {
                Ok(gpu) => Ok(ResolvedCompute {
                    description: format!("gpu: {}", gpu.adapter()),
                    gpu: Some(Arc::new(gpu)),
                }),
                Err(e) => Ok(ResolvedCompute {
                    gpu: None,
                    description: format!("cpu ({e})"),
                }),
            },
        }
    }
}
