//! Training the waypoint network: batches from [`Sample`]s, the published loss, Adam with its
//! moments kept in the checkpoint (so a run resumes exactly), and safetensors (de)serialisation.
//!
//! Loss (the published ObjectReact objective): `0.5 · 0.01 · MSE(distance) + 0.5 · MSE(rollout)`.
//! Optimiser: Adam, learning rate 7e-4, betas (0.9, 0.98), as published.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use mnav_core::rng::SplitMix64;

use crate::dataset::{CostInput, Sample};
use crate::encoding::{CHANNELS, INPUT_HW};
use crate::network::{PixelReactConfig, PixelReactNet, WAYPOINTS};

/// Errors of training and checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("an empty batch")]
    EmptyBatch,
}

/// Optimiser settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamConfig {
    pub learning_rate: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            learning_rate: 7e-4,
            beta1: 0.9,
            beta2: 0.98,
            epsilon: 1e-8,
        }
    }
}

/// The network inputs and targets of a batch.
pub fn batch_tensors(
    samples: &[&Sample],
    input: CostInput,
    device: &Device,
) -> Result<(Tensor, Tensor, Tensor), TrainError> {
    if samples.is_empty() {
        return Err(TrainError::EmptyBatch);
    }
    let (h, w) = INPUT_HW;
    let b = samples.len();
    let mut x = Vec::with_capacity(b * h * w * CHANNELS);
    let mut y: Vec<f32> = Vec::with_capacity(b * WAYPOINTS * 4);
    let mut d = Vec::with_capacity(b);
    for s in samples {
        x.extend_from_slice(&s.encode(input).data);
        y.extend(s.waypoints.iter().flat_map(|w| w.to_array()));
        d.push(s.distance);
    }
    Ok((
        Tensor::from_vec(x, (b, h, w, CHANNELS), device)?,
        Tensor::from_vec(y, (b, WAYPOINTS, 4), device)?,
        Tensor::from_vec(d, b, device)?,
    ))
}

/// The published loss of network outputs against targets.
fn rollout_loss(out: crate::network::Rollout, y: &Tensor, d: &Tensor) -> Result<Tensor, TrainError> {
    let action = (out.waypoints - y)?.sqr()?.mean_all()?;
    let distance = (out.distance - d)?.sqr()?.mean_all()?;
    Ok(((distance * 0.005)? + (action * 0.5)?)?)
}

/// A network under training with its Adam state.
pub struct Trainer {
    pub net: PixelReactNet,
    varmap: VarMap,
    adam: AdamConfig,
    /// Adam's first and second moments per variable name.
    moments: BTreeMap<String, (Var, Var)>,
    /// Optimiser steps taken.
    pub step: u64,
    device: Device,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("step", &self.step)
            .field("adam", &self.adam)
            .finish()
    }
}

impl Trainer {
    /// A fresh network with candle's default initialisation, seeded.
    pub fn new(config: &PixelReactConfig, adam: AdamConfig, seed: u64) -> Result<Self, TrainError> {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let net = PixelReactNet::new(config, vb)?;
        seeded_init(&varmap, seed)?;
        let mut moments = BTreeMap::new();
        for (name, var) in varmap.data().lock().map_err(|_| poisoned())?.iter() {
            let zeros = || Var::zeros(var.shape(), DType::F32, &device);
            moments.insert(name.clone(), (zeros()?, zeros()?));
        }
        Ok(Self {
            net,
            varmap,
            adam,
            moments,
            step: 0,
            device,
        })
    }

    /// The published loss of a batch (training mode: batch statistics).
    pub fn loss(&self, x: &Tensor, y: &Tensor, d: &Tensor) -> Result<Tensor, TrainError> {
        rollout_loss(self.net.forward_t(x, true)?, y, d)
    }

    /// One Adam step on a batch; returns the loss before the step.
    pub fn train_step(&mut self, samples: &[&Sample], input: CostInput) -> Result<f32, TrainError> {
        let (x, y, d) = batch_tensors(samples, input, &self.device)?;
        let loss = self.loss(&x, &y, &d)?;
        self.adam_step(&loss)
    }

    /// One Adam step of the MLP and heads alone on given embeddings `[B, embed]` (the encoder's
    /// variables get no gradient): fitting the heads to context-averaged embeddings.
    pub fn heads_step(&mut self, embeddings: &Tensor, y: &Tensor, d: &Tensor) -> Result<f32, TrainError> {
        let loss = rollout_loss(self.net.heads(&embeddings.detach())?, y, d)?;
        self.adam_step(&loss)
    }

    /// [`Self::heads_step`]'s loss without a step.
    pub fn evaluate_heads(&self, embeddings: &Tensor, y: &Tensor, d: &Tensor) -> Result<f32, TrainError> {
        Ok(rollout_loss(self.net.heads(embeddings)?, y, d)?.to_scalar::<f32>()?)
    }

    /// The embeddings `[N, embed]` of samples in evaluation mode (running statistics), detached.
    pub fn embed(&self, samples: &[&Sample], input: CostInput) -> Result<Tensor, TrainError> {
        let (x, _, _) = batch_tensors(samples, input, &self.device)?;
        Ok(self.net.embed_t(&x, false)?.detach())
    }

    /// Starts from trained weights (from [`Self::weights_bytes`] or a checkpoint) with fresh Adam
    /// moments: fine-tuning.
    pub fn from_weights(
        config: &PixelReactConfig,
        adam: AdamConfig,
        bytes: &[u8],
    ) -> Result<Self, TrainError> {
        let trainer = Self::new(config, adam, 0)?;
        let loaded = candle_core::safetensors::load_buffer(bytes, &trainer.device)?;
        {
            let vars = trainer.varmap.data().lock().map_err(|_| poisoned())?;
            for (name, var) in vars.iter() {
                var.set(&checked_tensor(&loaded, name, var)?)?;
            }
        }
        Ok(trainer)
    }

    /// Adam on every variable `loss` has a gradient for; returns the loss.
    fn adam_step(&mut self, loss: &Tensor) -> Result<f32, TrainError> {
        let grads = loss.backward()?;
        self.step += 1;
        let t = self.step as i32;
        let AdamConfig {
            learning_rate,
            beta1,
            beta2,
            epsilon,
        } = self.adam;
        let correction1 = 1.0 - beta1.powi(t);
        let correction2 = 1.0 - beta2.powi(t);
        let vars = self.varmap.data().lock().map_err(|_| poisoned())?;
        for (name, var) in vars.iter() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue; // batch-norm running statistics (and frozen parts) have no gradient
            };
            let Some((m, v)) = self.moments.get(name) else {
                continue;
            };
            let m_new = ((m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let v_new = ((v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let update = ((&m_new / correction1)? / ((&v_new / correction2)?.sqrt()? + epsilon)?)?;
            var.set(&(var.as_tensor() - (update * learning_rate)?)?)?;
            m.set(&m_new)?;
            v.set(&v_new)?;
        }
        Ok(loss.to_scalar::<f32>()?)
    }

    /// Loss on samples in evaluation mode (running statistics), without a step.
    pub fn evaluate(&self, samples: &[&Sample], input: CostInput) -> Result<f32, TrainError> {
        let (x, y, d) = batch_tensors(samples, input, &self.device)?;
        Ok(rollout_loss(self.net.forward_t(&x, false)?, &y, &d)?.to_scalar::<f32>()?)
    }

    /// The weights alone (what the controller loads), as safetensors bytes.
    pub fn weights_bytes(&self) -> Result<Vec<u8>, TrainError> {
        self.weights_bytes_with(None)
    }

    /// The weights with string metadata (say [`CONTEXT_METADATA`]).
    pub fn weights_bytes_with(
        &self,
        metadata: Option<BTreeMap<String, String>>,
    ) -> Result<Vec<u8>, TrainError> {
        let vars = self.varmap.data().lock().map_err(|_| poisoned())?;
        let tensors: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        serialize(&tensors, metadata)
    }

    /// Weights, Adam moments and the step count, as safetensors bytes.
    pub fn checkpoint_bytes(&self, metadata: &BTreeMap<String, String>) -> Result<Vec<u8>, TrainError> {
        let vars = self.varmap.data().lock().map_err(|_| poisoned())?;
        let mut tensors: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        for (name, (m, v)) in &self.moments {
            tensors.push((format!("adam.m.{name}"), m.as_tensor().clone()));
            tensors.push((format!("adam.v.{name}"), v.as_tensor().clone()));
        }
        let mut meta = metadata.clone();
        meta.insert("step".into(), self.step.to_string());
        serialize(&tensors, Some(meta))
    }

    /// Restores a checkpoint written by [`Self::checkpoint_bytes`] into this trainer.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<BTreeMap<String, String>, TrainError> {
        let loaded = candle_core::safetensors::load_buffer(bytes, &self.device)?;
        let vars = self.varmap.data().lock().map_err(|_| poisoned())?;
        let fetch = |name: &str, like: &Var| checked_tensor(&loaded, name, like);
        for (name, var) in vars.iter() {
            var.set(&fetch(name, var)?)?;
            if let Some((m, v)) = self.moments.get(name) {
                m.set(&fetch(&format!("adam.m.{name}"), m)?)?;
                v.set(&fetch(&format!("adam.v.{name}"), v)?)?;
            }
        }
        let meta = read_metadata(bytes)?;
        self.step = meta
            .get("step")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| TrainError::Checkpoint("no step count in the metadata".into()))?;
        Ok(meta)
    }
}

/// Re-initialises every matrix (convolution and linear weights, `[out, in]`) with He-normal values
/// from a seeded generator, and linear biases with zeros: candle's CPU generator cannot be seeded.
/// Batch-norm parameters and statistics keep their defaults (scale 1, shift 0, mean 0, variance 1).
fn seeded_init(varmap: &VarMap, seed: u64) -> Result<(), TrainError> {
    let vars = varmap.data().lock().map_err(|_| poisoned())?;
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let mut rng = SplitMix64::new(seed ^ 0x9E37_79B9_7F4A_7C15);
    let mut next = move || rng.unit_f64();
    for name in names {
        let var = &vars[name];
        let dims = var.dims().to_vec();
        if name.contains(".bn.") {
            continue;
        }
        let values: Vec<f32> = if dims.len() == 2 {
            let std = (2.0 / dims[1].max(1) as f64).sqrt();
            (0..dims[0] * dims[1])
                .map(|_| {
                    // Box–Muller.
                    let (u1, u2) = (next().max(1e-300), next());
                    (std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
                })
                .collect()
        } else {
            vec![0.0; var.elem_count()]
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

/// Tensor `name` of a loaded file, refused when missing or not shaped like `like`.
fn checked_tensor(
    loaded: &std::collections::HashMap<String, Tensor>,
    name: &str,
    like: &Var,
) -> Result<Tensor, TrainError> {
    let t = loaded
        .get(name)
        .ok_or_else(|| TrainError::Checkpoint(format!("missing tensor {name}")))?;
    if t.dims() != like.dims() {
        return Err(TrainError::Checkpoint(format!(
            "{name} has shape {:?}, the network expects {:?}",
            t.dims(),
            like.dims()
        )));
    }
    Ok(t.clone())
}

fn poisoned() -> TrainError {
    TrainError::Checkpoint("the variable map lock was poisoned".into())
}

fn serialize(
    tensors: &[(String, Tensor)],
    metadata: Option<BTreeMap<String, String>>,
) -> Result<Vec<u8>, TrainError> {
    let mut raw: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let values = t.flatten_all()?.to_vec1::<f32>()?;
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        raw.push((name.clone(), t.dims().to_vec(), bytes));
    }
    serialize_f32(&raw, metadata)
}

/// Safetensors bytes of F32 tensors given as (name, shape, little-endian bytes).
fn serialize_f32(
    raw: &[(String, Vec<usize>, Vec<u8>)],
    metadata: Option<BTreeMap<String, String>>,
) -> Result<Vec<u8>, TrainError> {
    let views = raw
        .iter()
        .map(|(name, shape, bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    let meta = metadata.map(|m| m.into_iter().collect());
    safetensors::serialize(views, meta).map_err(|e| TrainError::Checkpoint(e.to_string()))
}

/// The string metadata of a safetensors buffer.
pub fn read_metadata(bytes: &[u8]) -> Result<BTreeMap<String, String>, TrainError> {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    Ok(meta
        .metadata()
        .clone()
        .map(|m| m.into_iter().collect())
        .unwrap_or_default())
}

/// Metadata key of a weights file: how many earlier views' embeddings its heads were trained to
/// average with the current one ([`crate::EmbeddingContext`]); absent means 0.
pub const CONTEXT_METADATA: &str = "context";

/// The context a weights file was trained for (its [`CONTEXT_METADATA`], 0 when absent).
pub fn weights_context(bytes: &[u8]) -> Result<usize, TrainError> {
    match read_metadata(bytes)?.get(CONTEXT_METADATA) {
        None => Ok(0),
        Some(v) => v
            .parse()
            .map_err(|_| TrainError::Checkpoint(format!("{CONTEXT_METADATA} metadata {v:?} is not a count"))),
    }
}

/// The element-wise mean of weights files of one network (safetensors bytes, F32), with
/// `metadata` as the result's metadata. Averaging networks fine-tuned from the same checkpoint
/// keeps what each learnt, where they differ, halfway (the shipped files are such a mean, see
/// `weights/README.md`). Sums in f32 in the order given, then divides by the count, so a mean of
/// two is exactly `(a + b) / 2` rounded once. Refused when the files' tensor names, shapes or
/// types differ.
pub fn average_weights(files: &[&[u8]], metadata: BTreeMap<String, String>) -> Result<Vec<u8>, TrainError> {
    let Some((first, rest)) = files.split_first() else {
        return Err(TrainError::Checkpoint("no weights to average".into()));
    };
    // Name → (shape, values).
    type Tensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;
    let read = |bytes: &[u8]| -> Result<Tensors, TrainError> {
        let file = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        let mut out = BTreeMap::new();
        for (name, view) in file.tensors() {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(TrainError::Checkpoint(format!(
                    "{name} is {:?}, not F32",
                    view.dtype()
                )));
            }
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            out.insert(name, (view.shape().to_vec(), values));
        }
        Ok(out)
    };
    let mut sum = read(first)?;
    for (k, bytes) in rest.iter().enumerate() {
        let other = read(bytes)?;
        if other.keys().ne(sum.keys()) {
            return Err(TrainError::Checkpoint(format!(
                "weights file {} holds other tensors than the first",
                k + 2
            )));
        }
        for (name, (shape, values)) in other {
            let (want, acc) = sum
                .get_mut(&name)
                .ok_or_else(|| TrainError::Checkpoint(format!("missing tensor {name}")))?;
            if *want != shape {
                return Err(TrainError::Checkpoint(format!(
                    "{name} has shape {shape:?} in weights file {}, {want:?} in the first",
                    k + 2
                )));
            }
            acc.iter_mut().zip(values).for_each(|(a, v)| *a += v);
        }
    }
    let n = files.len() as f32;
    let raw: Vec<(String, Vec<usize>, Vec<u8>)> = sum
        .into_iter()
        .map(|(name, (shape, values))| {
            let bytes = values.iter().flat_map(|v| (v / n).to_le_bytes()).collect();
            (name, shape, bytes)
        })
        .collect();
    serialize_f32(&raw, (!metadata.is_empty()).then_some(metadata))
}

/// Loads trained weights (from [`Trainer::weights_bytes`] or a checkpoint) for inference.
pub fn load_network(
    config: &PixelReactConfig,
    bytes: &[u8],
    device: &Device,
) -> Result<PixelReactNet, TrainError> {
    let tensors = candle_core::safetensors::load_buffer(bytes, device)?;
    let vb = VarBuilder::from_tensors(tensors.into_iter().collect(), DType::F32, device);
    PixelReactNet::new(config, vb)
        .map_err(|e| TrainError::Checkpoint(format!("weights do not fit the network: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{NO_OBJECT, PLANE};

    /// Samples whose rollout is a function of where the goal-ness peak is: left half → turn left.
    fn toy_samples(n: usize) -> Vec<Sample> {
        (0..n)
            .map(|i| {
                let left = i % 2 == 0;
                let waypixel: Vec<u8> = (0..PLANE)
                    .map(|p| {
                        let x = p % 80;
                        if (x < 40) == left { 90 } else { 10 }
                    })
                    .collect();
                let side = if left { 1.0 } else { -1.0 };
                Sample {
                    waypixel,
                    wayobject: vec![NO_OBJECT; PLANE],
                    waypoints: std::array::from_fn(|k| {
                        mnav_core::Waypoint::new((k + 1) as f32, side * 0.3 * (k + 1) as f32, 1.0, 0.0)
                    }),
                    distance: 3.0,
                }
            })
            .collect()
    }

    /// A weights file of named F32 tensors.
    fn weights_file(tensors: &[(&str, Vec<usize>, Vec<f32>)], meta: Option<(&str, &str)>) -> Vec<u8> {
        let raw: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
            .iter()
            .map(|(n, shape, v)| {
                (
                    n.to_string(),
                    shape.clone(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            })
            .collect();
        serialize_f32(
            &raw,
            meta.map(|(k, v)| BTreeMap::from([(k.to_string(), v.to_string())])),
        )
        .unwrap()
    }

    #[test]
    fn averaging_weights_is_the_element_wise_mean_and_refuses_other_networks() {
        let a = weights_file(
            &[
                ("w", vec![2, 2], vec![1.0, 2.0, 3.0, 4.0]),
                ("b", vec![2], vec![0.1, -0.3]),
            ],
            Some((CONTEXT_METADATA, "5")),
        );
        let b = weights_file(
            &[
                ("w", vec![2, 2], vec![3.0, 2.0, -1.0, 0.5]),
                ("b", vec![2], vec![0.2, 0.7]),
            ],
            None,
        );
        let meta = BTreeMap::from([(CONTEXT_METADATA.to_string(), "5".to_string())]);
        let mean = average_weights(&[&a, &b], meta.clone()).unwrap();
        assert_eq!(read_metadata(&mean).unwrap(), meta);
        assert_eq!(weights_context(&mean).unwrap(), 5);
        let loaded = candle_core::safetensors::load_buffer(&mean, &Device::Cpu).unwrap();
        assert_eq!(
            loaded["w"].to_vec2::<f32>().unwrap(),
            vec![vec![2.0, 2.0], vec![1.0, 2.25]]
        );
        let bias = loaded["b"].to_vec1::<f32>().unwrap();
        assert_eq!(
            bias,
            vec![(0.1f32 + 0.2) / 2.0, (-0.3f32 + 0.7) / 2.0],
            "summed in f32, halved"
        );
        // The mean of one file is that file's tensors.
        let one = average_weights(&[&a], BTreeMap::new()).unwrap();
        let one = candle_core::safetensors::load_buffer(&one, &Device::Cpu).unwrap();
        assert_eq!(
            one["w"].to_vec2::<f32>().unwrap(),
            vec![vec![1.0, 2.0], vec![3.0, 4.0]]
        );

        let reshaped = weights_file(
            &[("w", vec![4], vec![0.0; 4]), ("b", vec![2], vec![0.0; 2])],
            None,
        );
        let err = average_weights(&[&a, &reshaped], BTreeMap::new())
            .unwrap_err()
            .to_string();
        assert!(err.contains("shape"), "{err}");
        let renamed = weights_file(
            &[("w", vec![2, 2], vec![0.0; 4]), ("c", vec![2], vec![0.0; 2])],
            None,
        );
        let err = average_weights(&[&a, &renamed], BTreeMap::new())
            .unwrap_err()
            .to_string();
        assert!(err.contains("other tensors"), "{err}");
        assert!(average_weights(&[], BTreeMap::new()).is_err());
        assert!(average_weights(&[&a, b"not safetensors"], BTreeMap::new()).is_err());
    }

    #[test]
    fn training_reduces_the_loss_and_resumes_exactly() {
        let samples = toy_samples(16);
        let batch: Vec<&Sample> = samples.iter().collect();
        let mut trainer = Trainer::new(&PixelReactConfig::small(), AdamConfig::default(), 7).unwrap();
        let first = trainer.train_step(&batch, CostInput::WayPixel).unwrap();
        for _ in 0..25 {
            trainer.train_step(&batch, CostInput::WayPixel).unwrap();
        }
        let later = trainer.train_step(&batch, CostInput::WayPixel).unwrap();
        assert!(later < 0.5 * first, "loss {first} -> {later}");
        // Seeded: the same seed gives the same network.
        let again = Trainer::new(&PixelReactConfig::small(), AdamConfig::default(), 7).unwrap();
        let fresh = Trainer::new(&PixelReactConfig::small(), AdamConfig::default(), 7).unwrap();
        assert_eq!(again.weights_bytes().unwrap(), fresh.weights_bytes().unwrap());

        // Resume: a restored trainer takes the very same next step.
        let bytes = trainer.checkpoint_bytes(&BTreeMap::new()).unwrap();
        let mut resumed = Trainer::new(&PixelReactConfig::small(), AdamConfig::default(), 99).unwrap();
        resumed.restore(&bytes).unwrap();
        assert_eq!(resumed.step, trainer.step);
        let a = trainer.train_step(&batch, CostInput::WayPixel).unwrap();
        let b = resumed.train_step(&batch, CostInput::WayPixel).unwrap();
        assert_eq!(a, b);

        // Inference from the weights alone matches the trainer's network.
        let net = load_network(
            &PixelReactConfig::small(),
            &trainer.weights_bytes().unwrap(),
            &Device::Cpu,
        )
        .unwrap();
        let (x, _, _) = batch_tensors(&batch[..2], CostInput::WayPixel, &Device::Cpu).unwrap();
        let want = trainer
            .net
            .forward_t(&x, false)
            .unwrap()
            .waypoints
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let got = net
            .forward_t(&x, false)
            .unwrap()
            .waypoints
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(want, got);
    }

    #[test]
    fn bad_checkpoints_are_refused() {
        let mut trainer = Trainer::new(&PixelReactConfig::small(), AdamConfig::default(), 1).unwrap();
        assert!(trainer.restore(b"not a checkpoint").is_err());
        let other = Trainer::new(&PixelReactConfig::published(), AdamConfig::default(), 1).unwrap();
        let err = trainer
            .restore(&other.checkpoint_bytes(&BTreeMap::new()).unwrap())
            .unwrap_err();
        assert!(err.to_string().contains("shape"), "{err}");
        assert!(
            load_network(
                &PixelReactConfig::small(),
                &other.weights_bytes().unwrap(),
                &Device::Cpu
            )
            .is_err()
        );
    }

    #[test]
    fn heads_training_leaves_the_encoder_and_keeps_its_metadata() {
        let samples = toy_samples(16);
        let batch: Vec<&Sample> = samples.iter().collect();
        let base = Trainer::new(&PixelReactConfig::small(), AdamConfig::default(), 3).unwrap();
        let mut meta = BTreeMap::new();
        meta.insert(CONTEXT_METADATA.to_string(), "5".to_string());
        let bytes = base.weights_bytes_with(Some(meta)).unwrap();
        assert_eq!(weights_context(&bytes).unwrap(), 5);
        assert_eq!(weights_context(&base.weights_bytes().unwrap()).unwrap(), 0);

        let mut tuned =
            Trainer::from_weights(&PixelReactConfig::small(), AdamConfig::default(), &bytes).unwrap();
        assert_eq!(tuned.weights_bytes().unwrap(), base.weights_bytes().unwrap());
        let e = tuned.embed(&batch, CostInput::WayPixel).unwrap();
        let (_, y, d) = batch_tensors(&batch, CostInput::WayPixel, &Device::Cpu).unwrap();
        let first = tuned.evaluate_heads(&e, &y, &d).unwrap();
        for _ in 0..40 {
            tuned.heads_step(&e, &y, &d).unwrap();
        }
        let later = tuned.evaluate_heads(&e, &y, &d).unwrap();
        assert!(later < 0.5 * first, "loss {first} -> {later}");
        // The encoder is untouched: the same embeddings.
        let again = tuned.embed(&batch, CostInput::WayPixel).unwrap();
        let diff = (again - &e).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
        assert!(
            Trainer::from_weights(&PixelReactConfig::published(), AdamConfig::default(), &bytes).is_err()
        );
    }
}
