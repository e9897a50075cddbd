//! Adam (Kingma & Ba), PyTorch's defaults of the issue: lr 1e-3, betas (0.9, 0.999), eps 1e-8.

use super::Grads;
use crate::model::Weights;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Parameters per parallel task of an update.
const CHUNK: usize = 1 << 15;

#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
    pub m: BTreeMap<String, Vec<f32>>,
    pub v: BTreeMap<String, Vec<f32>>,
}

impl Adam {
    pub fn new(lr: f64) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
        }
    }

    /// One update of every parameter that has a gradient.
    pub fn step(&mut self, weights: &mut Weights, grads: &Grads) {
        self.t += 1;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let c1 = 1.0 - self.beta1.powi(self.t as i32);
        let c2 = 1.0 - self.beta2.powi(self.t as i32);
        let step = (self.lr / c1) as f32;
        let c2_sqrt = c2.sqrt() as f32;
        for (name, g) in grads {
            let p = &mut weights
                .params
                .get_mut(name)
                .expect("gradient of a known parameter")
                .data;
            let m = self
                .m
                .entry(name.clone())
                .or_insert_with(|| vec![0.0; g.len()]);
            let v = self
                .v
                .entry(name.clone())
                .or_insert_with(|| vec![0.0; g.len()]);
            let eps = self.eps as f32;
            // Element-wise, so splitting the tensor across threads changes no result.
            p.par_chunks_mut(CHUNK)
                .zip(m.par_chunks_mut(CHUNK))
                .zip(v.par_chunks_mut(CHUNK))
                .zip(g.par_chunks(CHUNK))
                .for_each(|(((p, m), v), g)| {
                    for i in 0..g.len() {
                        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                        p[i] -= step * m[i] / (v[i].sqrt() / c2_sqrt + eps);
                    }
                });
        }
    }
}
