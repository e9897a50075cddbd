//! `unshuffle bench train`: one training step (forward, backward, Adam) of a model on the
//! native backend, batch 64 of 16-token scenes from the synthetic fixture, as steps/s and
//! GFLOP/s against the host's measured peak. A step is counted as 3 forward passes of FLOPs
//! (the backward pass costs about twice the forward's).

use super::chains::forward_flops;
use super::{machine, median, table};
use crate::error::Result;
use crate::model::{ModelConfig, Weights};
use crate::train::adam::Adam;
use crate::train::fixture::synthetic_dataset;
use crate::train::TrainConfig;
use std::time::Instant;

#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    pub config: String,
    pub batch: usize,
    pub steps_timed: usize,
    pub step_ms: f64,
    pub gflops: f64,
    pub peak_share: f64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub host_peak_gflops: f64,
    pub rows: Vec<Row>,
}

pub fn run(configs: &[(&str, ModelConfig)], batch: usize, min_seconds: f64) -> Result<Report> {
    eprintln!("measuring the host's peak f32 rate ...");
    let peak = machine::peak_gflops(1.0);
    // 8 objects per scene: 8 query + 8 context tokens.
    let data = synthetic_dataset(1, batch, 8);
    let mut rows = Vec::new();
    for (name, config) in configs {
        eprintln!("  {name}, batch {batch}");
        let mut weights = Weights::init(config.clone(), 1)?;
        let mut adam = Adam::new(1e-3);
        let cfg = TrainConfig {
            batch,
            val_episodes: batch,
            ..TrainConfig::default()
        };
        // A training-shaped batch (the first episodes at fixed steps): loss, gradients, Adam.
        let step = |w: &mut Weights, adam: &mut Adam| -> Result<f64> {
            let t = Instant::now();
            let b = crate::train::trainer::fixed_batch(w, &data, &cfg)?;
            let (_, grads) = crate::train::loss_and_grads(w, &b)?;
            adam.step(w, &grads);
            Ok(t.elapsed().as_secs_f64())
        };
        let warm = step(&mut weights, &mut adam)?;
        let k = ((min_seconds / warm).ceil() as usize).clamp(3, 100);
        let mut samples: Vec<f64> = (0..k)
            .map(|_| step(&mut weights, &mut adam))
            .collect::<Result<_>>()?;
        let t = median(&mut samples);
        let flops = 3.0 * forward_flops(config, batch, 8, 8);
        rows.push(Row {
            config: name.to_string(),
            batch,
            steps_timed: k,
            step_ms: t * 1e3,
            gflops: flops / t / 1e9,
            peak_share: flops / t / 1e9 / peak,
        });
    }
    Ok(Report {
        host_peak_gflops: peak,
        rows,
    })
}

impl Report {
    pub fn to_table(&self) -> String {
        let header = ["config", "batch", "steps", "ms/step", "GFLOP/s", "% peak"];
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| {
                vec![
                    r.config.clone(),
                    r.batch.to_string(),
                    r.steps_timed.to_string(),
                    format!("{:.1}", r.step_ms),
                    format!("{:.1}", r.gflops),
                    format!("{:.1}", 100.0 * r.peak_share),
                ]
            })
            .collect();
        format!(
            "backend: cpu (native, {} threads); host peak {:.1} GFLOP/s\n\n{}",
            rayon::current_num_threads(),
            self.host_peak_gflops,
            table(&header, &rows)
        )
    }
}
