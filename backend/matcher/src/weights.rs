//! Loading a MASt3R checkpoint by its official PyTorch tensor names, and the crate's error type.
//!
//! Two formats are read:
//! * `.safetensors` (as written by `safetensors.torch.save_model` / the Hugging Face hub mixin),
//!   read from bytes (no mmap, no `unsafe`);
//! * the released `.pth` (a PyTorch zip pickle) whose state dict is stored under the key `"model"`
//!   (a file without that key is read as a bare state dict).
//!
//! `save_model` drops shared aliases, so a safetensors export holds only
//! `...dpt.scratch.layer{1..4}_rn.weight`, while the `.pth` state dict also lists
//! `...dpt.scratch.layer_rn.{0..3}.weight`. [`Mast3rWeights::get`] resolves either name to whichever
//! one is stored (`layer_rn.K` ⟷ `layer{K+1}_rn`).
//!
//! Every tensor is returned as `f32` on the device given at load time.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

/// File name of the released checkpoint published by NAVER.
pub const OFFICIAL_CHECKPOINT_FILE: &str = "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth";
/// Hugging Face repository of the released checkpoint.
pub const OFFICIAL_CHECKPOINT_HF_REPO: &str = "naver/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric";

/// Errors of the matcher crate.
#[derive(Debug, thiserror::Error)]
pub enum MatcherError {
    /// The checkpoint file does not exist.
    #[error(
        "MASt3R checkpoint not found at {path}: expected a file named `{expected}`. The official \
         checkpoint is published by NAVER as `{OFFICIAL_CHECKPOINT_FILE}` (github.com/naver/mast3r, \
         Hugging Face `{OFFICIAL_CHECKPOINT_HF_REPO}`); a safetensors export of it also works"
    )]
    CheckpointNotFound {
        /// The path that was tried.
        path: PathBuf,
        /// The file name that was expected there.
        expected: String,
    },
    /// The checkpoint file could not be read.
    #[error("cannot read MASt3R checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The checkpoint file has an extension other than `.pth`, `.pt` or `.safetensors`.
    #[error("unsupported checkpoint format for {path}: expected `.pth` or `.safetensors`")]
    UnsupportedFormat {
        /// The file.
        path: PathBuf,
    },
    /// A tensor the model needs is not in the checkpoint.
    #[error("tensor `{name}` is missing from the MASt3R checkpoint")]
    MissingTensor {
        /// Official tensor name.
        name: String,
    },
    /// A tensor has another shape than the configuration implies.
    #[error("tensor `{name}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        /// Official tensor name.
        name: String,
        /// Shape implied by the configuration.
        expected: Vec<usize>,
        /// Shape stored in the checkpoint.
        found: Vec<usize>,
    },
    /// Invalid configuration or input (message says which).
    #[error("{0}")]
    Config(String),
    /// An error from candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Result alias of the matcher crate.
pub type Result<T> = std::result::Result<T, MatcherError>;

/// The other name of a DPT `layer_rn` alias, if `name` is one (`...scratch.layer_rn.K.weight` ⟷
/// `...scratch.layer{K+1}_rn.weight`, K in 0..4).
pub fn layer_rn_alias(name: &str) -> Option<String> {
    const LIST: &str = "scratch.layer_rn.";
    if let Some(pos) = name.find(LIST) {
        let rest = &name[pos + LIST.len()..];
        let (idx, tail) = rest.split_once('.')?;
        let k: usize = idx.parse().ok()?;
        if k < 4 {
            return Some(format!("{}scratch.layer{}_rn.{tail}", &name[..pos], k + 1));
        }
        return None;
    }
    const NUM: &str = "scratch.layer";
    let pos = name.find(NUM)?;
    let rest = &name[pos + NUM.len()..];
    let (idx, tail) = rest.split_once("_rn.")?;
    let k: usize = idx.parse().ok()?;
    if (1..=4).contains(&k) {
        Some(format!("{}scratch.layer_rn.{}.{tail}", &name[..pos], k - 1))
    } else {
        None
    }
}

/// A MASt3R state dict by official tensor names (see the module docs).
#[derive(Debug, Clone)]
pub struct Mast3rWeights {
    tensors: HashMap<String, Tensor>,
    device: Device,
}

impl Mast3rWeights {
    /// Wraps tensors already in memory (converted to `f32` on `device`).
    pub fn from_tensors(tensors: HashMap<String, Tensor>, device: &Device) -> Result<Self> {
        let tensors = tensors
            .into_iter()
            .map(|(k, t)| Ok((k, t.to_device(device)?.to_dtype(DType::F32)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        Ok(Self {
            tensors,
            device: device.clone(),
        })
    }

    /// Loads a checkpoint, choosing the format by extension (`.safetensors`, or `.pth` / `.pt`).
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => Self::from_safetensors_file(path, device),
            Some("pth") | Some("pt") => Self::from_pth_file(path, device),
            _ => Err(MatcherError::UnsupportedFormat {
                path: path.to_path_buf(),
            }),
        }
    }

    /// Loads a `.safetensors` file (read into memory, no mmap).
    pub fn from_safetensors_file(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        check_exists(path, "model.safetensors")?;
        let bytes = std::fs::read(path).map_err(|source| MatcherError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_safetensors_bytes(&bytes, device)
    }

    /// Loads safetensors data from a byte buffer.
    pub fn from_safetensors_bytes(bytes: &[u8], device: &Device) -> Result<Self> {
        let tensors = candle_core::safetensors::load_buffer(bytes, device)?;
        Self::from_tensors(tensors, device)
    }

    /// Loads the released PyTorch `.pth` checkpoint (state dict under `"model"`, or a bare state dict).
    pub fn from_pth_file(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        check_exists(path, OFFICIAL_CHECKPOINT_FILE)?;
        let list = match candle_core::pickle::read_all_with_key(path, Some("model")) {
            Ok(list) if !list.is_empty() => list,
            first => {
                // No "model" entry: maybe a bare state dict.
                let bare = candle_core::pickle::read_all(path)?;
                if bare.is_empty() {
                    return Err(match first {
                        Err(e) => e.into(),
                        Ok(_) => MatcherError::Config(format!(
                            "no tensors found in PyTorch checkpoint {}",
                            path.display()
                        )),
                    });
                }
                bare
            }
        };
        Self::from_tensors(list.into_iter().collect(), device)
    }

    /// Device of the tensors.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Number of stored tensors (aliases not counted twice).
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// True when no tensor is stored.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Stored tensor names (sorted).
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        v.sort_unstable();
        v
    }

    /// True when `name` (or its `layer_rn` alias) is stored.
    pub fn contains(&self, name: &str) -> bool {
        self.lookup(name).is_some()
    }

    fn lookup(&self, name: &str) -> Option<&Tensor> {
        self.tensors
            .get(name)
            .or_else(|| layer_rn_alias(name).and_then(|alias| self.tensors.get(&alias)))
    }

    /// The tensor stored under `name` (or its `layer_rn` alias).
    pub fn get(&self, name: &str) -> Result<Tensor> {
        self.lookup(name)
            .cloned()
            .ok_or_else(|| MatcherError::MissingTensor {
                name: name.to_string(),
            })
    }

    /// The tensor stored under `name`, checked to have shape `expected`.
    pub fn get_with_shape(&self, name: &str, expected: &[usize]) -> Result<Tensor> {
        let t = self.get(name)?;
        if t.dims() != expected {
            return Err(MatcherError::ShapeMismatch {
                name: name.to_string(),
                expected: expected.to_vec(),
                found: t.dims().to_vec(),
            });
        }
        Ok(t)
    }

    /// A candle [`VarBuilder`] over the same tensors (both names of every `layer_rn` alias present).
    pub fn var_builder(&self) -> VarBuilder<'static> {
        let mut map = self.tensors.clone();
        for (name, t) in &self.tensors {
            if let Some(alias) = layer_rn_alias(name) {
                map.entry(alias).or_insert_with(|| t.clone());
            }
        }
        VarBuilder::from_tensors(map, DType::F32, &self.device)
    }
}

fn check_exists(path: &Path, expected_default: &str) -> Result<()> {
    if path.is_file() {
        return Ok(());
    }
    let expected = path
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_string)
        .unwrap_or_else(|| expected_default.to_string());
    Err(MatcherError::CheckpointNotFound {
        path: path.to_path_buf(),
        expected,
    })
}
