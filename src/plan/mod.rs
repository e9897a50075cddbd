//! From the sampler's output to a plan (SPEC section 8): predictions (where each shuffled-side
//! component belongs, with a confidence and a placement), the plan (the predictions worth
//! acting on, and the openness actions) and `plan.json`. Executing a plan in the simulator is
//! `eval::execute`'s.

pub mod align;
pub mod assign;
pub mod predict;
pub mod recorded;

pub use predict::{components, infer, nearest_partners, paired, predictions, Component, Plan};

use crate::scene::geometry::angle_between_yaws;
pub use crate::tokens::OpennessAction;
use align::Alignment;
use serde::{Deserialize, Serialize};

/// Where a method says one shuffled-side component belongs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// The component's mean mu_i (where the object is now), metres.
    pub from: [f64; 3],
    /// The predicted goal-side mean mu~_i and covariance Sigma~_i.
    pub to: [f64; 3],
    pub to_covariance: [[f64; 3]; 3],
    /// 0..1: with the pointer decoder the chain-averaged probability of the chosen partner
    /// (SPEC section 7); baselines that pair deterministically give 1.
    pub confidence: f64,
    /// 0..1: the share of chains that chose this partner themselves (the regress decoder:
    /// that land within 10 cm of the chains' mean); 1 for the baselines.
    #[serde(default = "one")]
    pub agreement: f64,
    /// The motion carrying the component's points onto its partner's, when they aligned: the
    /// picked object's box is moved by it (else SPEC's rule places it at `to`).
    #[serde(default)]
    pub align: Option<Alignment>,
}

/// The thresholds of planning and execution (chosen on the validation split).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanParams {
    /// Moves shorter than this (|mu~ - mu|, metres) are not made.
    pub move_threshold: f64,
    /// Predictions less confident than this are not acted on.
    pub min_confidence: f64,
    /// How far from mu_i the object picked may be, metres.
    pub pick_radius: f64,
    /// How a picked object is placed.
    pub placement: Placement,
    /// Which of a prediction's scores `min_confidence` applies to (and moves are ordered by).
    #[serde(default)]
    pub confidence: Confidence,
}

fn one() -> f64 {
    1.0
}

/// The score that decides whether to act on a prediction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Confidence {
    /// The chain-averaged probability of the chosen partner (SPEC section 7).
    #[default]
    Probability,
    /// The share of chains that chose that partner.
    Agreement,
}

impl Prediction {
    /// The prediction's score under `c`.
    pub fn score(&self, c: Confidence) -> f64 {
        match c {
            Confidence::Probability => self.confidence,
            Confidence::Agreement => self.agreement,
        }
    }
}

impl PlanParams {
    /// Checks the thresholds: finite, not negative, a confidence at most 1.
    pub fn validate(&self) -> crate::error::Result<()> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.move_threshold) && ok(self.pick_radius) && ok(self.min_confidence))
            || self.min_confidence > 1.0
        {
            return Err(crate::error::Error::InvalidConfig(format!(
                "move threshold {}, pick radius {} (finite, not negative), min confidence {} (0 to 1)",
                self.move_threshold, self.pick_radius, self.min_confidence
            )));
        }
        Ok(())
    }
}

/// How a picked object is placed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Placement {
    /// SPEC's rule: the box centre at the partner's mean, the yaw from its covariance.
    Mean,
    /// The box moved by the prediction's alignment of the two components' points, SPEC's rule
    /// where they did not align.
    Aligned,
}

/// Chosen on 200 validation episodes (README, "Results"): of move thresholds 0.05 / 0.1 / 0.2 m
/// and confidences 0.1 / 0.3 / 0.5, the smallest of each gave the shipped model the highest
/// Success and Fixed Strict; acting on the probability beat acting on the chains' agreement by
/// 4.5 points at 1 to 64 chains ("Results v2").
impl Default for PlanParams {
    fn default() -> Self {
        Self {
            move_threshold: 0.05,
            min_confidence: 0.1,
            pick_radius: 0.3,
            placement: Placement::Aligned,
            confidence: Confidence::Probability,
        }
    }
}

/// The planned moves of an episode: predictions far enough and confident enough, in order of
/// descending confidence (then query order).
pub fn plan(predictions: &[Prediction], p: &PlanParams) -> Vec<Prediction> {
    let mut moves: Vec<Prediction> = predictions
        .iter()
        .filter(|q| {
            let d = (0..3)
                .map(|a| (q.to[a] - q.from[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            d > p.move_threshold && q.score(p.confidence) >= p.min_confidence
        })
        .copied()
        .collect();
    moves.sort_by(|a, b| b.score(p.confidence).total_cmp(&a.score(p.confidence)));
    moves
}

/// The yaw for an object of `size` at current yaw `yaw` under SPEC's rule: when the floor-plane
/// (x, z) part of `cov` has lambda_max / lambda_min > 1.2, the longer floor-plane side goes
/// along its major axis (of the two such yaws, the nearer the current one).
pub fn placement_yaw(cov: &[[f64; 3]; 3], size: [f64; 3], yaw: f64) -> f64 {
    let (a, b, c) = (cov[0][0], cov[0][2], cov[2][2]);
    let mid = 0.5 * (a + c);
    let r = (0.25 * (a - c).powi(2) + b * b).sqrt();
    let (hi, lo) = (mid + r, mid - r);
    if !(lo > 0.0 && hi / lo > 1.2) {
        return yaw;
    }
    // Major axis angle from +x towards +z. Local x points at -yaw, local z at 90 - yaw.
    let theta = 0.5 * (2.0 * b).atan2(a - c).to_degrees();
    let base = if size[0] >= size[2] {
        -theta
    } else {
        90.0 - theta
    };
    [base, base + 180.0]
        .into_iter()
        .map(|y| y.rem_euclid(360.0))
        .min_by(|x, y| angle_between_yaws(*x, yaw).total_cmp(&angle_between_yaws(*y, yaw)))
        .unwrap_or(yaw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::geometry::OrientedBox;

    #[test]
    fn the_chosen_confidence_decides_and_orders_the_moves() {
        let at = |x: f64, confidence: f64, agreement: f64| Prediction {
            from: [0.0; 3],
            to: [x, 0.0, 0.0],
            to_covariance: [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]],
            confidence,
            agreement,
            align: None,
        };
        // Far enough, each strong on one score and weak on the other; one too short to move.
        let preds = [at(1.0, 0.9, 0.2), at(2.0, 0.3, 0.8), at(0.01, 1.0, 1.0)];
        let by = |confidence| {
            let p = PlanParams {
                min_confidence: 0.5,
                confidence,
                ..PlanParams::default()
            };
            plan(&preds, &p).iter().map(|q| q.to[0]).collect::<Vec<_>>()
        };
        assert_eq!(by(Confidence::Probability), [1.0]);
        assert_eq!(by(Confidence::Agreement), [2.0]);
        let all = PlanParams {
            min_confidence: 0.0,
            confidence: Confidence::Agreement,
            ..PlanParams::default()
        };
        let order: Vec<f64> = plan(&preds, &all).iter().map(|q| q.to[0]).collect();
        assert_eq!(order, [2.0, 1.0]);
    }

    #[test]
    fn elongated_covariances_turn_the_long_side_along_their_major_axis() {
        // Variance along x: a box longer in x keeps yaw 0 (or 180); longer in z turns 90.
        let along_x = [[0.04, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]];
        assert!(angle_between_yaws(placement_yaw(&along_x, [0.3, 0.1, 0.1], 10.0), 0.0) < 1e-9);
        let y = placement_yaw(&along_x, [0.1, 0.1, 0.3], 80.0);
        assert!((y - 90.0).abs() < 1e-9 || (y - 270.0).abs() < 1e-9, "{y}");
        // Round in the floor plane: the yaw stays.
        let round = [[0.02, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.021]];
        assert_eq!(placement_yaw(&round, [0.3, 0.1, 0.1], 33.0), 33.0);
        // The placed box's long side really lies along the axis.
        let diag = [
            [0.025, 0.015, 0.015],
            [0.015, 0.01, 0.0],
            [0.015, 0.0, 0.025],
        ];
        let yaw = placement_yaw(&diag, [0.4, 0.1, 0.1], 0.0);
        let b = OrientedBox {
            center: [0.0; 3],
            yaw,
            size: [0.4, 0.1, 0.1],
        };
        let x = b.rotate([1.0, 0.0, 0.0]);
        assert!(
            (x[0].abs() - x[2].abs()).abs() < 1e-9 && x[0] * x[2] > 0.0,
            "{x:?}"
        );
    }
}
