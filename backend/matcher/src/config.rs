//! Sizes of a MASt3R network (`AsymmetricMASt3R`, head `catmlp+dpt`, output `pts3d+desc24`).
//!
//! Every size is a field so that the same code runs the released
//! `MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric` checkpoint ([`Mast3rConfig::default`]) and the
//! tiny parity fixture in `shared/fixtures/mast3r-tiny` ([`Mast3rConfig::tiny_fixture`]).
//!
//! # JSON format ([`Mast3rConfig::from_json`])
//!
//! A flat JSON object whose keys are the field names of [`Mast3rConfig`], for example
//!
//! ```json
//! { "enc_embed_dim": 64, "enc_depth": 3, "enc_num_heads": 4,
//!   "dec_embed_dim": 48, "dec_depth": 4, "dec_num_heads": 3,
//!   "dpt_feature_dim": 32, "dpt_last_dim": 16, "dpt_layer_dims": [8, 16, 32, 64],
//!   "local_feat_hidden_dim_factor": 1.5 }
//! ```
//!
//! Any key left out takes the released checkpoint's value; unknown keys are rejected. The parsed
//! configuration is validated (head dims divisible by 4 for RoPE2D, non-zero sizes).

use serde::{Deserialize, Serialize};

use crate::weights::MatcherError;

/// All sizes of a MASt3R network. See the module docs for the JSON format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Mast3rConfig {
    /// Encoder token width E (1024 released).
    pub enc_embed_dim: usize,
    /// Number of encoder blocks (24 released).
    pub enc_depth: usize,
    /// Encoder attention heads (16 released).
    pub enc_num_heads: usize,
    /// Decoder token width Dd (768 released).
    pub dec_embed_dim: usize,
    /// Number of decoder blocks per view (12 released).
    pub dec_depth: usize,
    /// Decoder attention heads (12 released).
    pub dec_num_heads: usize,
    /// MLP hidden width = `int(dim * mlp_ratio)` (4 released).
    pub mlp_ratio: f64,
    /// Patch side in pixels (16).
    pub patch_size: usize,
    /// RoPE2D frequency base (100, from `pos_embed = "RoPE100"`).
    pub rope_base: f64,
    /// RoPE2D frequency scale F0 (1).
    pub rope_f0: f64,
    /// Epsilon of every LayerNorm (1e-6).
    pub layernorm_eps: f64,
    /// DPT fusion width (256 released).
    pub dpt_feature_dim: usize,
    /// DPT head intermediate width (128 released).
    pub dpt_last_dim: usize,
    /// DPT `act_postprocess` output widths ([96, 192, 384, 768] released).
    pub dpt_layer_dims: [usize; 4],
    /// Local-feature MLP hidden width = `int(factor * (E + Dd))` (4 released).
    pub local_feat_hidden_dim_factor: f64,
    /// Local descriptor dimension (24).
    pub desc_dim: usize,
}

impl Default for Mast3rConfig {
    /// The released `MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric` sizes.
    fn default() -> Self {
        Self {
            enc_embed_dim: 1024,
            enc_depth: 24,
            enc_num_heads: 16,
            dec_embed_dim: 768,
            dec_depth: 12,
            dec_num_heads: 12,
            mlp_ratio: 4.0,
            patch_size: 16,
            rope_base: 100.0,
            rope_f0: 1.0,
            layernorm_eps: 1e-6,
            dpt_feature_dim: 256,
            dpt_last_dim: 128,
            dpt_layer_dims: [96, 192, 384, 768],
            local_feat_hidden_dim_factor: 4.0,
            desc_dim: 24,
        }
    }
}

impl Mast3rConfig {
    /// The sizes of the tiny parity fixture (`shared/fixtures/mast3r-tiny/config.json`).
    pub fn tiny_fixture() -> Self {
        Self {
            enc_embed_dim: 64,
            enc_depth: 3,
            enc_num_heads: 4,
            dec_embed_dim: 48,
            dec_depth: 4,
            dec_num_heads: 3,
            dpt_feature_dim: 32,
            dpt_last_dim: 16,
            dpt_layer_dims: [8, 16, 32, 64],
            local_feat_hidden_dim_factor: 1.5,
            ..Self::default()
        }
    }

    /// Parses a flat JSON object with the field names of this struct (see the module docs) and
    /// validates it. Missing keys take the released checkpoint's values.
    pub fn from_json(json: &str) -> Result<Self, MatcherError> {
        let cfg: Self = serde_json::from_str(json)
            .map_err(|e| MatcherError::Config(format!("invalid MASt3R config JSON: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the sizes for consistency (non-zero, divisible head dims, RoPE2D needs head_dim % 4 == 0).
    pub fn validate(&self) -> Result<(), MatcherError> {
        let bad = |msg: String| Err(MatcherError::Config(msg));
        for (name, v) in [
            ("enc_embed_dim", self.enc_embed_dim),
            ("enc_depth", self.enc_depth),
            ("enc_num_heads", self.enc_num_heads),
            ("dec_embed_dim", self.dec_embed_dim),
            ("dec_depth", self.dec_depth),
            ("dec_num_heads", self.dec_num_heads),
            ("patch_size", self.patch_size),
            ("dpt_feature_dim", self.dpt_feature_dim),
            ("dpt_last_dim", self.dpt_last_dim),
            ("desc_dim", self.desc_dim),
        ] {
            if v == 0 {
                return bad(format!("{name} must be non-zero"));
            }
        }
        for (name, dim, heads) in [
            ("encoder", self.enc_embed_dim, self.enc_num_heads),
            ("decoder", self.dec_embed_dim, self.dec_num_heads),
        ] {
            if !dim.is_multiple_of(heads) {
                return bad(format!("{name}: embed dim {dim} not divisible by {heads} heads"));
            }
            if !(dim / heads).is_multiple_of(4) {
                return bad(format!(
                    "{name}: head dim {} must be a multiple of 4 for RoPE2D",
                    dim / heads
                ));
            }
        }
        let positive = |v: f64| v > 0.0;
        if !positive(self.mlp_ratio) || !positive(self.local_feat_hidden_dim_factor) {
            return bad("mlp_ratio and local_feat_hidden_dim_factor must be positive".into());
        }
        if !positive(self.rope_base) || !(positive(self.layernorm_eps) || self.layernorm_eps == 0.0) {
            return bad("rope_base must be positive and layernorm_eps non-negative".into());
        }
        Ok(())
    }

    /// Encoder head dimension E / heads.
    pub fn enc_head_dim(&self) -> usize {
        self.enc_embed_dim / self.enc_num_heads
    }

    /// Decoder head dimension Dd / heads.
    pub fn dec_head_dim(&self) -> usize {
        self.dec_embed_dim / self.dec_num_heads
    }

    /// Encoder MLP hidden width `int(E * mlp_ratio)`.
    pub fn enc_mlp_hidden(&self) -> usize {
        (self.enc_embed_dim as f64 * self.mlp_ratio) as usize
    }

    /// Decoder MLP hidden width `int(Dd * mlp_ratio)`.
    pub fn dec_mlp_hidden(&self) -> usize {
        (self.dec_embed_dim as f64 * self.mlp_ratio) as usize
    }

    /// DPT hooks into the head input list: `[0, D*2/4, D*3/4, D]` (integer division, D = dec_depth).
    pub fn dpt_hooks(&self) -> [usize; 4] {
        let d = self.dec_depth;
        [0, d * 2 / 4, d * 3 / 4, d]
    }

    /// Widths of the hooked token maps: `[E, Dd, Dd, Dd]`.
    pub fn dim_tokens(&self) -> [usize; 4] {
        [
            self.enc_embed_dim,
            self.dec_embed_dim,
            self.dec_embed_dim,
            self.dec_embed_dim,
        ]
    }

    /// Length of the head input list: D + 1 (encoder output, then every decoder layer).
    pub fn num_head_inputs(&self) -> usize {
        self.dec_depth + 1
    }

    /// Input width of the local-feature MLP: E + Dd.
    pub fn local_feat_in_dim(&self) -> usize {
        self.enc_embed_dim + self.dec_embed_dim
    }

    /// Hidden width of the local-feature MLP: `int(factor * (E + Dd))`.
    pub fn local_feat_hidden_dim(&self) -> usize {
        (self.local_feat_hidden_dim_factor * self.local_feat_in_dim() as f64) as usize
    }

    /// Output width of the local-feature MLP: (desc_dim + 1) · patch².
    pub fn local_feat_out_dim(&self) -> usize {
        (self.desc_dim + 1) * self.patch_size * self.patch_size
    }
}
