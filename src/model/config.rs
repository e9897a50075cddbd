//! The model configuration, stored as JSON in the weights file's `__metadata__` (SPEC section 6)
//! so a weights file says everything needed to sample with it.

use crate::bridge::{Objective, ScheduleConfig};
use crate::error::{Error, Result};
use crate::tokens::{POSITION_SCALE, TOKEN};

/// Version of the weights format (names, shapes, metadata).
pub const FORMAT_VERSION: u32 = 1;

/// How the query outputs are decoded.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Decoder {
    /// The paper's MLP: Linear(d, d) -> GELU -> Linear(d, 10) on the query tokens.
    #[default]
    Regress,
    /// Attention over the context anchors plus a stay option (SPEC section 6).
    Pointer,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelConfig {
    pub format_version: u32,
    /// Model width d.
    pub d: usize,
    /// Encoder layers L.
    pub layers: usize,
    /// Attention heads h.
    pub heads: usize,
    pub decoder: Decoder,
    pub objective: Objective,
    pub schedule: ScheduleConfig,
    /// s_p, metres per token position unit.
    pub position_scale: f64,
    /// 1 keeps a token slot, 0 zeroes it (ablations: coordinate-only keeps slots 0-2, 10-12).
    pub token_mask: Vec<u8>,
    /// The perception settings of the tokens it was trained on (`perception::pipeline::Record`
    /// as JSON; absent in the version 1 models, which are taken to be of v1's settings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<serde_json::Value>,
    /// The token sets it was trained on, when several or of a condition (`train --data A
    /// --data B`): their mixture, each set's own record. Absent for one clean set, whose
    /// record is `perception`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub training_sets: Vec<TrainingSet>,
    /// Beyond SPEC (issue 32): the token slots' standardisation, fitted on the training tokens
    /// and applied before the token encoder (folded into its first layer on upload). Absent:
    /// the tokens go in as they are (the models before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub standardise: Option<Affine>,
    /// Beyond SPEC (issue 32): the pairwise attention and pointer bias (`model::pairs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pair_bias: Option<PairBias>,
}

/// One token set of a model's training mixture.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainingSet {
    /// The set's directory, as given to `train`.
    pub path: String,
    pub episodes: usize,
    /// The condition its episodes were observed under (`perceive --condition`).
    pub condition: String,
    /// Its perception settings and depth noise (`perception::pipeline::Record` as JSON).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<serde_json::Value>,
}

impl ModelConfig {
    /// `small`: d=128, L=4, h=4 (the shipped default).
    pub fn small() -> Self {
        Self::with_shape(128, 4, 4)
    }

    /// `paper`: d=512, L=6, h=8.
    pub fn paper() -> Self {
        Self::with_shape(512, 6, 8)
    }

    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "small" => Ok(Self::small()),
            "paper" => Ok(Self::paper()),
            _ => Err(Error::InvalidConfig(format!(
                "unknown model config `{name}` (expected small or paper)"
            ))),
        }
    }

    fn with_shape(d: usize, layers: usize, heads: usize) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            d,
            layers,
            heads,
            decoder: Decoder::Regress,
            objective: Objective::Grad,
            schedule: ScheduleConfig::default(),
            position_scale: POSITION_SCALE,
            token_mask: vec![1; TOKEN],
            perception: None,
            training_sets: Vec::new(),
            standardise: None,
            pair_bias: None,
        }
    }

    /// The token mask as the bits the token kernel takes.
    pub fn slot_bits(&self) -> u32 {
        self.token_mask
            .iter()
            .enumerate()
            .fold(0, |bits, (i, &keep)| bits | ((keep != 0) as u32) << i)
    }

    /// Checks the numbers a forward pass relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::InvalidConfig(msg));
        if self.format_version != FORMAT_VERSION {
            return bad(format!(
                "weights format version {} (this build reads {FORMAT_VERSION})",
                self.format_version
            ));
        }
        if self.d == 0
            || !self.d.is_multiple_of(2)
            || self.heads == 0
            || !self.d.is_multiple_of(self.heads)
        {
            return bad(format!(
                "d = {} must be even and a multiple of h = {}",
                self.d, self.heads
            ));
        }
        if let Some(v) = self.token_mask.iter().find(|&&v| v > 1) {
            return bad(format!(
                "token_mask holds {v}: each slot is 0 (zeroed) or 1 (kept)"
            ));
        }
        if self.token_mask.len() != TOKEN {
            return bad(format!(
                "token_mask has {} slots, tokens have {TOKEN}",
                self.token_mask.len()
            ));
        }
        if let Some(a) = &self.standardise {
            a.check(TOKEN, "standardise").or_else(bad)?;
        }
        if let Some(p) = &self.pair_bias {
            p.features
                .check(PAIR_FEATURES, "pair_bias.features")
                .or_else(bad)?;
            if self.decoder != Decoder::Pointer {
                return bad("the pair bias needs the pointer decoder".into());
            }
        }
        crate::bridge::Schedule::new(self.schedule).map(|_| ())
    }
}

/// Length of the comparison vector (see [`compare`]).
pub const PAIR_FEATURES: usize = 13;

/// Hidden width of the pair MLP.
pub const PAIR_HIDDEN: usize = 32;

/// A per-slot affine map x -> (x - shift) * scale, fitted on the training tokens (mean and
/// 1/std, the std floored at [`MIN_STD`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Affine {
    pub shift: Vec<f32>,
    pub scale: Vec<f32>,
}

/// Standard deviations below this are taken as this (constant slots stay finite).
pub const MIN_STD: f64 = 1e-3;

impl Affine {
    /// Mean and 1/std of each of the `width` columns of `rows` (row-major).
    pub fn fit(rows: &[f32], width: usize) -> Self {
        let n = (rows.len() / width).max(1) as f64;
        let mut mean = vec![0.0f64; width];
        for row in rows.chunks_exact(width) {
            mean.iter_mut().zip(row).for_each(|(m, &v)| *m += v as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; width];
        for row in rows.chunks_exact(width) {
            for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        Self {
            shift: mean.iter().map(|&m| m as f32).collect(),
            scale: var
                .iter()
                .map(|&v| (1.0 / (v / n).sqrt().max(MIN_STD)) as f32)
                .collect(),
        }
    }

    pub fn apply(&self, rows: &mut [f32]) {
        let w = self.shift.len();
        for row in rows.chunks_exact_mut(w) {
            for ((v, s), k) in row.iter_mut().zip(&self.shift).zip(&self.scale) {
                *v = (*v - s) * k;
            }
        }
    }

    /// Holds `width` finite columns with positive scales.
    pub fn check(&self, width: usize, what: &str) -> Result<(), String> {
        if self.shift.len() != width || self.scale.len() != width {
            return Err(format!(
                "{what} has {} shifts and {} scales, expected {width}",
                self.shift.len(),
                self.scale.len()
            ));
        }
        let bad = self.shift.iter().any(|v| !v.is_finite())
            || self.scale.iter().any(|v| !(v.is_finite() && *v > 0.0));
        if bad {
            return Err(format!("{what} holds a non-finite shift or a scale <= 0"));
        }
        Ok(())
    }
}

/// The pair bias's settings, in the model config.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairBias {
    /// The comparison vectors' standardisation, fitted on the training pairs.
    pub features: Affine,
}
