//! The whole network: backbone plus the two heads, and where its sizes come from.
//!
//! Sizes come from a JSON file (the flat [`Mast3rConfig`] form, or the fixture's `config.json` form
//! with `constructor_kwargs` and `head_overrides`), or are read off the checkpoint's tensor shapes.
//! Shapes do not give the number of attention heads; those follow the released model's head width
//! of 64 when inferred.

use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::Value;

use crate::backbone::{EncodedView, ViewTokens};
use crate::head::{HeadConfig, HeadDescriptors, HeadOutput, MastHead};
use crate::weights::MatcherError;
use crate::{Mast3rBackbone, Mast3rConfig, Mast3rWeights};

/// Head width of the released model, used when the number of heads is inferred from shapes.
const RELEASED_HEAD_DIM: usize = 64;

impl HeadConfig {
    /// The head sizes that go with a network configuration.
    pub fn for_network(config: &Mast3rConfig) -> Self {
        HeadConfig {
            feature_dim: config.dpt_feature_dim,
            last_dim: config.dpt_last_dim,
            layer_dims: config.dpt_layer_dims,
            hooks: config.dpt_hooks(),
            dim_tokens: config.dim_tokens(),
            enc_dim: config.enc_embed_dim,
            dec_dim: config.dec_embed_dim,
            local_feat_hidden: config.local_feat_hidden_dim(),
            desc_dim: config.desc_dim,
            patch_size: config.patch_size,
        }
    }
}

/// MASt3R: backbone and both heads.
#[derive(Debug)]
pub struct Mast3r {
    config: Mast3rConfig,
    backbone: Mast3rBackbone,
    head1: MastHead,
    head2: MastHead,
}

/// The network's outputs for model(image 1, image 2): view 1's points in its own frame, view 2's
/// points in view 1's frame (`pts3d_in_other_view`), confidences and descriptors, channels last.
#[derive(Debug, Clone)]
pub struct PairOutput {
    pub view1: HeadOutput,
    pub view2: HeadOutput,
}

impl Mast3r {
    /// Builds the network from loaded weights.
    pub fn from_weights(config: &Mast3rConfig, weights: &Mast3rWeights) -> Result<Self, MatcherError> {
        config.validate()?;
        Self::assemble(
            config,
            Mast3rBackbone::load(config, weights)?,
            weights.var_builder(),
        )
    }

    /// The network from its backbone and the heads' weights under `vb`.
    fn assemble(
        config: &Mast3rConfig,
        backbone: Mast3rBackbone,
        vb: candle_nn::VarBuilder,
    ) -> Result<Self, MatcherError> {
        let head_config = HeadConfig::for_network(config);
        let head = |k: usize| {
            MastHead::load(&head_config, vb.pp(format!("downstream_head{k}")))
                .map_err(|e| MatcherError::Config(e.to_string()))
        };
        Ok(Self {
            config: config.clone(),
            head1: head(1)?,
            head2: head(2)?,
            backbone,
        })
    }

    /// The network in `config`'s shapes with random weights (normal, σ 0.02, in the backbone;
    /// candle's initialisers in the heads): for benchmarks, which time the shapes, not the outputs.
    pub fn with_random_weights(config: &Mast3rConfig, device: &Device) -> Result<Self, MatcherError> {
        Self::from_weights(config, &random_weights(config, device)?)
    }

    /// Loads a checkpoint (`.pth` or `.safetensors`); sizes from `config` or, when `None`, from the
    /// checkpoint's shapes.
    pub fn load(path: &Path, config: Option<&Mast3rConfig>, device: &Device) -> Result<Self, MatcherError> {
        let (config, weights) = load_checkpoint(path, config, device)?;
        Self::from_weights(&config, &weights)
    }

    pub fn config(&self) -> &Mast3rConfig {
        &self.config
    }

    /// The device the weights live on (inputs must be prepared there).
    pub fn device(&self) -> &Device {
        self.backbone.device()
    }

    /// The backbone (encoder and decoders).
    pub fn backbone(&self) -> &Mast3rBackbone {
        &self.backbone
    }

    /// Both heads on the decoders' outputs of a pair (batch of one).
    pub fn heads(&self, v1: &ViewTokens, v2: &ViewTokens) -> Result<(HeadOutput, HeadOutput), MatcherError> {
        Ok((
            self.head1
                .forward(&v1.hidden, v1.grid, self.image_size(v1.grid))
                .map_err(head_error)?,
            self.head2
                .forward(&v2.hidden, v2.grid, self.image_size(v2.grid))
                .map_err(head_error)?,
        ))
    }

    /// model(img1, img2) for `[1, 3, H, W]` normalised images (the backbone checks their shape).
    pub fn infer(&self, img1: &Tensor, img2: &Tensor) -> Result<PairOutput, MatcherError> {
        let (v1, v2) = self.backbone.forward(img1, img2)?;
        let (view1, view2) = self.heads(&v1, &v2)?;
        Ok(PairOutput { view1, view2 })
    }
}

/// The work a navigation loop needs, split where its parts can be reused: the encoder sees one
/// image at a time, so a map frame's encoding is computed once ([`Mast3r::encode`]); a camera frame
/// is encoded once, its own pointmap comes from the self-pair ([`Mast3r::self_geometry`]) and its
/// pairs with the map frames are decoded as one batch, the heads computing only the descriptors
/// matching reads ([`Mast3r::pair_descriptors`]).
impl Mast3r {
    /// The encoder's output for a `[1, 3, H, W]` normalised image.
    pub fn encode(&self, image: &Tensor) -> Result<EncodedView, MatcherError> {
        self.backbone.encode(image)
    }

    /// Head 1's outputs of model(image, image) from the image's encoding: its pointmap in its own
    /// frame, confidences and descriptors.
    pub fn self_geometry(&self, view: &EncodedView) -> Result<HeadOutput, MatcherError> {
        let (v1, _) = self.backbone.decode(view, view)?;
        self.head1
            .forward(&v1.hidden, v1.grid, self.image_size(view.grid))
            .map_err(head_error)
    }

    /// Both views' descriptors of model(query, other) for every one of `others`, their decoders
    /// run as one batch.
    pub fn pair_descriptors(
        &self,
        query: &EncodedView,
        others: &[&EncodedView],
    ) -> Result<Vec<[HeadDescriptors; 2]>, MatcherError> {
        let Some((queries, references)) = batch_pairs(query, others)? else {
            return Ok(Vec::new());
        };
        let (v1, v2) = self.backbone.decode(&queries, &references)?;
        // Head inputs of batch item `b`: the encoder's and the last decoder layer's tokens.
        let item = |hidden: &[Tensor], b: usize| -> Result<Vec<Tensor>, MatcherError> {
            let (Some(first), Some(last)) = (hidden.first(), hidden.last()) else {
                return Err(MatcherError::Config("empty decoder output".into()));
            };
            Ok(vec![first.narrow(0, b, 1)?, last.narrow(0, b, 1)?])
        };
        (0..others.len())
            .map(|b| {
                let d1 = self
                    .head1
                    .descriptors(&item(&v1.hidden, b)?, v1.grid, self.image_size(query.grid))
                    .map_err(head_error)?;
                let d2 = self
                    .head2
                    .descriptors(&item(&v2.hidden, b)?, v2.grid, self.image_size(others[b].grid))
                    .map_err(head_error)?;
                Ok([d1, d2])
            })
            .collect()
    }

    /// The image size of a token grid.
    fn image_size(&self, (gh, gw): (usize, usize)) -> (usize, usize) {
        let p = self.config.patch_size;
        (gh * p, gw * p)
    }
}

/// A checkpoint's weights (`.pth` or `.safetensors`) and the network's sizes: `config` when
/// given, else read off the weights' shapes ([`infer_config`]).
pub fn load_checkpoint(
    path: &Path,
    config: Option<&Mast3rConfig>,
    device: &Device,
) -> Result<(Mast3rConfig, Mast3rWeights), MatcherError> {
    let weights = Mast3rWeights::load(path, device)?;
    let config = match config {
        Some(c) => c.clone(),
        None => infer_config(&weights)?,
    };
    Ok((config, weights))
}

/// Every tensor of the network in `config`'s shapes, random (normal, σ 0.02, in the backbone;
/// candle's initialisers in the heads), under the checkpoint's names: for benchmarks of any
/// backend.
pub fn random_weights(config: &Mast3rConfig, device: &Device) -> Result<Mast3rWeights, MatcherError> {
    config.validate()?;
    let mut tensors = std::collections::HashMap::new();
    for (name, shape) in Mast3rBackbone::expected_tensors(config) {
        tensors.insert(name, Tensor::randn(0f32, 0.02, shape, device)?);
    }
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
    let head_config = HeadConfig::for_network(config);
    for k in [1, 2] {
        MastHead::load(&head_config, vb.pp(format!("downstream_head{k}")))
            .map_err(|e| MatcherError::Config(e.to_string()))?;
    }
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| MatcherError::Config("the heads' variables are poisoned".into()))?;
    for (name, var) in vars.iter() {
        tensors.insert(name.clone(), var.as_tensor().clone());
    }
    drop(vars);
    Mast3rWeights::from_tensors(tensors, device)
}

/// Where the work of a navigation loop's MASt3R runs ([`Mast3r`]'s split of it): this crate's
/// network (CPU, or candle's CUDA), or another — the wgpu one in `mnav-gpu`. Encodings and outputs
/// are on the CPU between calls, so any backend can take over from another.
pub trait Mast3rBackend: Send + Sync {
    /// One line naming where it runs.
    fn describe(&self) -> String;
    /// [`Mast3r::encode`].
    fn encode(&self, image: &Tensor) -> Result<EncodedView, MatcherError>;
    /// [`Mast3r::self_geometry`].
    fn self_geometry(&self, view: &EncodedView) -> Result<HeadOutput, MatcherError>;
    /// [`Mast3r::pair_descriptors`].
    fn pair_descriptors(
        &self,
        query: &EncodedView,
        others: &[&EncodedView],
    ) -> Result<Vec<[HeadDescriptors; 2]>, MatcherError>;
}

impl std::fmt::Debug for dyn Mast3rBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe())
    }
}

impl Mast3rBackend for Mast3r {
    fn describe(&self) -> String {
        match self.device() {
            Device::Cpu => "cpu".into(),
            Device::Cuda(_) => "cuda".into(),
            Device::Metal(_) => "metal".into(),
        }
    }

    fn encode(&self, image: &Tensor) -> Result<EncodedView, MatcherError> {
        Mast3r::encode(self, image)
    }

    fn self_geometry(&self, view: &EncodedView) -> Result<HeadOutput, MatcherError> {
        Mast3r::self_geometry(self, view)
    }

    fn pair_descriptors(
        &self,
        query: &EncodedView,
        others: &[&EncodedView],
    ) -> Result<Vec<[HeadDescriptors; 2]>, MatcherError> {
        Mast3r::pair_descriptors(self, query, others)
    }
}

/// The pairs (query, other) for every one of `others` as one batch of each view: the query
/// repeated, the others stacked (one token grid among them); `None` for no others.
pub fn batch_pairs(
    query: &EncodedView,
    others: &[&EncodedView],
) -> Result<Option<(EncodedView, EncodedView)>, MatcherError> {
    let Some(first) = others.first() else {
        return Ok(None);
    };
    if let Some(other) = others.iter().find(|o| o.grid != first.grid) {
        return Err(MatcherError::Config(format!(
            "a batch of views needs one size: token grids {:?} and {:?}",
            first.grid, other.grid
        )));
    }
    let batch = |views: Vec<&Tensor>| -> Result<Tensor, MatcherError> { Ok(Tensor::cat(&views, 0)?) };
    Ok(Some((
        EncodedView {
            tokens: batch(vec![&query.tokens; others.len()])?,
            grid: query.grid,
        },
        EncodedView {
            tokens: batch(others.iter().map(|o| &o.tokens).collect())?,
            grid: first.grid,
        },
    )))
}

fn head_error(e: crate::head::HeadError) -> MatcherError {
    MatcherError::Config(e.to_string())
}

/// Reads sizes from JSON: the flat [`Mast3rConfig`] form, or the parity fixture's `config.json` form
/// (`constructor_kwargs` with the CroCo / MASt3R argument names, `head_overrides` for the DPT and
/// local-feature sizes the official head factory hard-codes).
pub fn config_from_json(json: &str) -> Result<Mast3rConfig, MatcherError> {
    let cleaned = python_json_to_json(json);
    let value: Value =
        serde_json::from_str(&cleaned).map_err(|e| MatcherError::Config(format!("config JSON: {e}")))?;
    let Some(kwargs) = value.get("constructor_kwargs") else {
        return Mast3rConfig::from_json(json);
    };
    let mut config = Mast3rConfig::default();
    let int = |v: &Value, key: &str| v.get(key).and_then(Value::as_u64).map(|n| n as usize);
    let set = |slot: &mut usize, v: Option<usize>| {
        if let Some(v) = v {
            *slot = v;
        }
    };
    set(&mut config.enc_embed_dim, int(kwargs, "enc_embed_dim"));
    set(&mut config.enc_depth, int(kwargs, "enc_depth"));
    set(&mut config.enc_num_heads, int(kwargs, "enc_num_heads"));
    set(&mut config.dec_embed_dim, int(kwargs, "dec_embed_dim"));
    set(&mut config.dec_depth, int(kwargs, "dec_depth"));
    set(&mut config.dec_num_heads, int(kwargs, "dec_num_heads"));
    set(&mut config.patch_size, int(kwargs, "patch_size"));
    if let Some(r) = kwargs.get("mlp_ratio").and_then(Value::as_f64) {
        config.mlp_ratio = r;
    }
    if let Some(pos) = kwargs.get("pos_embed").and_then(Value::as_str) {
        let base = pos.strip_prefix("RoPE").and_then(|b| b.parse::<f64>().ok());
        config.rope_base = base.ok_or_else(|| {
            MatcherError::Config(format!("pos_embed {pos:?}: only RoPE<base> is supported"))
        })?;
    }
    if let Some(head) = value.get("head_overrides") {
        set(&mut config.dpt_feature_dim, int(head, "dpt_feature_dim"));
        set(&mut config.dpt_last_dim, int(head, "dpt_last_dim"));
        if let Some(dims) = head.get("dpt_layer_dims").and_then(Value::as_array) {
            let dims: Vec<usize> = dims
                .iter()
                .filter_map(Value::as_u64)
                .map(|d| d as usize)
                .collect();
            config.dpt_layer_dims = dims.try_into().map_err(|_| {
                MatcherError::Config("head_overrides.dpt_layer_dims must hold 4 numbers".into())
            })?;
        }
        if let Some(f) = head.get("local_feat_hidden_dim_factor").and_then(Value::as_f64) {
            config.local_feat_hidden_dim_factor = f;
        }
    }
    config.validate()?;
    Ok(config)
}

/// Python's `json.dump` writes `Infinity`, `-Infinity` and `NaN` (the fixture's depth and confidence
/// modes hold them); they become `null` here, outside strings, so standard JSON parsing works.
fn python_json_to_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
            rest = &rest[c.len_utf8()..];
            continue;
        }
        if let Some(token) = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t))
        {
            out.push_str("null");
            rest = &rest[token.len()..];
            continue;
        }
        in_string = c == '"';
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// Sizes read off a checkpoint's tensor shapes.
pub fn infer_config(weights: &Mast3rWeights) -> Result<Mast3rConfig, MatcherError> {
    let dims = |name: &str| -> Result<Vec<usize>, MatcherError> { Ok(weights.get(name)?.dims().to_vec()) };
    let count = |prefix: &str| {
        (0..)
            .take_while(|i| weights.contains(&format!("{prefix}.{i}.norm1.weight")))
            .count()
    };
    let patch = dims("patch_embed.proj.weight")?;
    let enc = patch[0];
    let dec = dims("decoder_embed.weight")?[0];
    let fc1 = dims("enc_blocks.0.mlp.fc1.weight")?[0];
    let head = "downstream_head1";
    let layer_dims: Vec<usize> = (0..4)
        .map(|i| dims(&format!("{head}.dpt.act_postprocess.{i}.0.weight")).map(|d| d[0]))
        .collect::<Result<_, _>>()?;
    let hidden = dims(&format!("{head}.head_local_features.fc1.weight"))?[0];
    let out = dims(&format!("{head}.head_local_features.fc2.weight"))?[0];
    let p = patch[2];
    let config = Mast3rConfig {
        enc_embed_dim: enc,
        enc_depth: count("enc_blocks"),
        enc_num_heads: (enc / RELEASED_HEAD_DIM).max(1),
        dec_embed_dim: dec,
        dec_depth: count("dec_blocks"),
        dec_num_heads: (dec / RELEASED_HEAD_DIM).max(1),
        mlp_ratio: fc1 as f64 / enc as f64,
        patch_size: p,
        dpt_feature_dim: dims(&format!("{head}.dpt.scratch.layer1_rn.weight"))?[0],
        dpt_last_dim: dims(&format!("{head}.dpt.head.2.weight"))?[0],
        dpt_layer_dims: [layer_dims[0], layer_dims[1], layer_dims[2], layer_dims[3]],
        local_feat_hidden_dim_factor: hidden as f64 / (enc + dec) as f64,
        desc_dim: (out / (p * p)).saturating_sub(1),
        ..Mast3rConfig::default()
    };
    config.validate()?;
    Ok(config)
}

/// MASt3R as a [`mnav_core::Matcher`]: images are [`crate::PreparedImage`]s (see [`crate::load_image`]).
#[derive(Debug)]
pub struct Mast3rMatcher {
    pub model: Mast3r,
    pub options: crate::MatchOptions,
    /// Where the reciprocal-NN look-ups run (e.g. a GPU); `None`: the CPU search. A search that
    /// fails hands the pair to the CPU search (same matches); reporting the failure is the
    /// search's owner's job.
    pub search: Option<std::sync::Arc<dyn crate::DescriptorSearch + Send + Sync>>,
}

impl std::fmt::Debug for dyn crate::DescriptorSearch + Send + Sync {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DescriptorSearch")
    }
}

impl mnav_core::Matcher for Mast3rMatcher {
    type Image = crate::PreparedImage;
    type Error = MatcherError;

    /// The self-pair model(image, image): its first view's points are in the image's own frame.
    fn geometry(&self, image: &Self::Image) -> Result<mnav_core::ImageGeometry, Self::Error> {
        let encoded = self.model.encode(&image.tensor)?;
        self.geometry_of(&encoded)
    }

    /// Reciprocal nearest neighbours of model(first, second)'s descriptors.
    fn correspondences(
        &self,
        first: &Self::Image,
        second: &Self::Image,
    ) -> Result<mnav_core::PairCorrespondences, Self::Error> {
        let (a, b) = (
            self.model.encode(&first.tensor)?,
            self.model.encode(&second.tensor)?,
        );
        let [pair] = <[_; 1]>::try_from(self.model.pair_descriptors(&a, &[&b])?)
            .map_err(|_| MatcherError::Config("one pair in, not one out".into()))?;
        self.match_descriptors(&pair)
    }
}

impl Mast3rMatcher {
    /// [`mnav_core::Matcher::geometry`] of an image already encoded ([`Mast3r::encode`]).
    pub fn geometry_of(&self, encoded: &EncodedView) -> Result<mnav_core::ImageGeometry, MatcherError> {
        Self::geometry_from(self.model.self_geometry(encoded)?)
    }

    /// The image geometry (pointmap and confidences) of a self-pair's head 1 outputs.
    pub fn geometry_from(out: HeadOutput) -> Result<mnav_core::ImageGeometry, MatcherError> {
        let size = mnav_core::ImageSize::new(out.width as u32, out.height as u32);
        let points = out.pts3d.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let pointmap =
            mnav_core::Pointmap::new(size, points).map_err(|e| MatcherError::Config(e.to_string()))?;
        Ok(mnav_core::ImageGeometry {
            pointmap,
            confidence: out.conf,
        })
    }

    /// Reciprocal nearest neighbours of a pair's descriptors ([`Mast3r::pair_descriptors`]): pixels
    /// of the first view with their match in the second.
    pub fn match_descriptors(
        &self,
        [v1, v2]: &[HeadDescriptors; 2],
    ) -> Result<mnav_core::PairCorrespondences, MatcherError> {
        let config_error = |e: crate::MatchError| MatcherError::Config(e.to_string());
        let d1 = crate::DescMap::new(v1.height, v1.width, v1.desc_dim, &v1.desc).map_err(config_error)?;
        let d2 = crate::DescMap::new(v2.height, v2.width, v2.desc_dim, &v2.desc).map_err(config_error)?;
        let found = match self.search.as_deref() {
            Some(search) => crate::fast_reciprocal_nns_with(&d1, &d2, &self.options, search).or_else(|e| {
                tracing::debug!("descriptor search failed ({e}); matching this pair on the CPU");
                crate::fast_reciprocal_nns(&d1, &d2, &self.options)
            }),
            None => crate::fast_reciprocal_nns(&d1, &d2, &self.options),
        }
        .map_err(config_error)?;
        let pixel = |xy: &[usize; 2]| mnav_core::Pixel::new(xy[0] as u32, xy[1] as u32);
        let matches = found
            .xy1
            .iter()
            .zip(&found.xy2)
            .map(|(a, b)| (pixel(a), pixel(b)))
            .collect();
        Ok(mnav_core::PairCorrespondences { matches })
    }
}

/// The device named on a command line: `cpu`, `cuda` or `cuda:N`. CUDA needs a build with the
/// `cuda` cargo feature (and the CUDA toolkit to compile it); without it the error says so.
pub fn device_by_name(name: &str) -> Result<Device, MatcherError> {
    let ordinal = match name.trim() {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => {
                return Err(MatcherError::Config(format!(
                    "unknown device `{name}`: expected cpu, cuda or cuda:N"
                )));
            }
        },
    };
    if !cfg!(feature = "cuda") {
        return Err(MatcherError::Config(format!(
            "device `{name}`: this build has no CUDA support; rebuild with `cargo build --release \
             --features cuda` (needs the CUDA toolkit's nvcc)"
        )));
    }
    Device::new_cuda(ordinal)
        .map_err(|e| MatcherError::Config(format!("cannot open CUDA device {ordinal}: {e}")))
}

#[cfg(test)]
mod device_tests {
    use super::*;

    #[test]
    fn device_names() {
        assert!(matches!(device_by_name("cpu"), Ok(Device::Cpu)));
        for bad in ["gpu", "cuda:", "cuda:x", ""] {
            let e = device_by_name(bad).unwrap_err().to_string();
            assert!(e.contains("expected cpu, cuda or cuda:N"), "{bad}: {e}");
        }
        if !cfg!(feature = "cuda") {
            let e = device_by_name("cuda:1").unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }
}
