//! Training settings (`unshuffle train`'s, recorded in every checkpoint).

use crate::error::{Error, Result};

/// Training settings; defaults are the (batch 64, Adam lr 1e-3).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub steps: u64,
    /// Episodes per step.
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Standard deviation of the Gaussian perturbation of input GMM means (token units; 0.005
    /// is 1 cm at s_p = 2 m), the paper's augmentation.
    pub augment_sigma: f64,
    pub checkpoint_every: u64,
    pub val_every: u64,
    /// Validation episodes used (the first ones of the split).
    pub val_episodes: usize,
    /// Weight of the pairing loss (`TrainBatch::pairing`; 0: the bridge objective alone).
    #[serde(default)]
    pub pairing: f64,
    /// Scale of the augmentation of every other token slot (extents, weight, colour, count;
    /// `train::batch`'s per-slot deviations at 1); 0 leaves them as perceived.
    #[serde(default)]
    pub augment_slots: f64,
    /// Share of the real queries whose bridge is drawn toward a wrong end (another real
    /// context token, or staying) at the upper half of the steps, the target still the
    /// partner: the denoiser learns to leave a wrong path. 0: every bridge toward its partner.
    #[serde(default)]
    pub wrong_share: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 1000,
            batch: 64,
            lr: 1e-3,
            seed: 0,
            augment_sigma: 0.005,
            checkpoint_every: 500,
            val_every: 100,
            val_episodes: 256,
            pairing: 0.0,
            augment_slots: 0.0,
            wrong_share: 0.0,
        }
    }
}

impl TrainConfig {
    /// Checks the numbers a run relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::InvalidConfig(msg));
        if self.steps == 0 {
            return bad("steps is 0: nothing to train".into());
        }
        if self.batch == 0 || self.checkpoint_every == 0 || self.val_every == 0 {
            return bad(format!(
                "batch {}, checkpoint every {}, validate every {}: each must be at least 1",
                self.batch, self.checkpoint_every, self.val_every
            ));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("lr {}: must be finite and positive", self.lr));
        }
        if !(self.pairing.is_finite() && self.pairing >= 0.0) {
            return bad(format!(
                "pairing loss weight {}: must be finite and not negative",
                self.pairing
            ));
        }
        if !(self.augment_sigma.is_finite() && self.augment_sigma >= 0.0) {
            return bad(format!(
                "augment sigma {}: must be finite and not negative",
                self.augment_sigma
            ));
        }
        if !(self.augment_slots.is_finite() && self.augment_slots >= 0.0) {
            return bad(format!(
                "slot augmentation {}: must be finite and not negative",
                self.augment_slots
            ));
        }
        if !(0.0..=1.0).contains(&self.wrong_share) {
            return bad(format!(
                "wrong-end share {}: must be between 0 and 1",
                self.wrong_share
            ));
        }
        Ok(())
    }
}
