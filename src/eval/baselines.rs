//! The baselines of SPEC section 8, each a pairing of the shuffled side's components with the
//! goal side's (`None`: stay): direct (both sides by weight), Kuhn-Munkres on the model's token
//! embeddings, and Kuhn-Munkres on geometry and colour.

use crate::backend::Device;
use crate::error::Result;
use crate::model::{Transformer, Weights};
use crate::plan::assign::assign_with_stay;
use crate::plan::predict::{real_rows, side_tokens};
use crate::tokens::{TokenBatch, ANCHOR, FEATURES, POSITION_SCALE, TOKEN};
use serde::Serialize;

/// A state's log pi (SPEC section 5).
const LOG_WEIGHT: usize = 9;

/// Direct: both sides' real components in descending weight, paired in that order (the
/// longer side's extra components stay).
pub fn direct(batch: &TokenBatch, e: usize) -> Vec<Option<usize>> {
    let order = |toks: &[f32], mask: &[u8], n: usize| {
        let mut idx: Vec<usize> = (0..n).filter(|&i| mask[e * n + i] == 1).collect();
        // Descending weight (log pi, slot 9), ties by index.
        idx.sort_by(|&a, &b| {
            toks[(e * n + b) * TOKEN + LOG_WEIGHT]
                .total_cmp(&toks[(e * n + a) * TOKEN + LOG_WEIGHT])
        });
        idx
    };
    let q = order(&batch.query, &batch.query_mask, batch.query_tokens);
    let c = order(&batch.context, &batch.context_mask, batch.context_tokens);
    let mut pairs = vec![None; q.len()];
    for (qi, cj) in q.iter().zip(&c) {
        pairs[*qi] = Some(*cj);
    }
    pairs
}

/// The first model's token encoder's output for every token of a batch (padded ones too),
/// `[E*Nc, d]` and `[E*Nq, d]` on the host: what the embedding baseline matches.
pub struct Embeddings {
    d: usize,
    context: Vec<f32>,
    query: Vec<f32>,
}

impl Embeddings {
    pub fn of(dev: &Device, w: &Weights, batch: &TokenBatch) -> Result<Self> {
        let model = Transformer::new(dev, w)?;
        let encode = |tokens: &[f32]| -> Result<Vec<f32>> {
            if tokens.is_empty() {
                return Ok(Vec::new());
            }
            dev.to_vec(&model.encode(dev, tokens)?)
        };
        Ok(Self {
            d: w.config.d,
            context: encode(&batch.context)?,
            query: encode(&batch.query)?,
        })
    }

    /// The real tokens' embeddings of episode `e` on one side (0 goal, 1 shuffled).
    fn side(&self, batch: &TokenBatch, e: usize, side: usize) -> Vec<&[f32]> {
        let emb = if side == 0 {
            &self.context
        } else {
            &self.query
        };
        real_rows(batch, e, side)
            .map(|r| &emb[r * self.d..][..self.d])
            .collect()
    }
}

/// Kuhn-Munkres on the cosine distance of the token embeddings (SPEC section 8), in f64.
pub fn km_embedding(emb: &Embeddings, batch: &TokenBatch, e: usize) -> Vec<Option<usize>> {
    let [c, q] = [0, 1].map(|side| emb.side(batch, e, side));
    let dot =
        |a: &[f32], b: &[f32]| -> f64 { a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum() };
    let norm = |v: &[f32]| dot(v, v).sqrt().max(1e-12);
    let cost: Vec<f64> = q
        .iter()
        .flat_map(|a| c.iter().map(move |b| 1.0 - dot(a, b) / (norm(a) * norm(b))))
        .collect();
    assign_with_stay(&cost, q.len(), c.len(), &vec![1.0; q.len()])
}

/// The geometry + colour baseline's cost (SPEC section 8): `rgb` ||rgb_i - rgb_j||_2 + `shape`
/// sum |token slots 3..5 difference| + `count` |ln count_i - ln count_j|, and `stay` for
/// leaving a query where it is; beyond SPEC, optional terms `distance` ||mu_i - mu_j|| and
/// `height` |y_i - y_j| (metres) and `weight` |ln pi_i - ln pi_j|. SPEC's starting point is 5,
/// 1, 3, 2. The default, 7.5,1,0,6,0.1,0.25,0, was tuned by coordinate descent on `TUNE` under
/// six conditions (`benches/tune_geometry.py`; README, "The geometry + colour matcher
/// re-tuned"): 71.25% Success averaged over them against 68.75% for the earlier default
/// 10,1,1,6 (chosen on version 1's episodes), most of it from dropping the count term.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct GeometryCost {
    pub rgb: f64,
    pub shape: f64,
    pub count: f64,
    pub stay: f64,
    pub distance: f64,
    pub height: f64,
    pub weight: f64,
}

impl Default for GeometryCost {
    fn default() -> Self {
        Self {
            rgb: 7.5,
            shape: 1.0,
            count: 0.0,
            stay: 6.0,
            distance: 0.1,
            height: 0.25,
            weight: 0.0,
        }
    }
}

impl std::fmt::Display for GeometryCost {
    /// `RGB,SHAPE,COUNT,STAY`, with `,DISTANCE,HEIGHT,WEIGHT` when any of those is set.
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{},{},{},{}",
            self.rgb, self.shape, self.count, self.stay
        )?;
        if [self.distance, self.height, self.weight] != [0.0; 3] {
            write!(f, ",{},{},{}", self.distance, self.height, self.weight)?;
        }
        Ok(())
    }
}

impl std::str::FromStr for GeometryCost {
    type Err = String;

    /// `RGB,SHAPE,COUNT,STAY[,DISTANCE,HEIGHT,WEIGHT]`, four or seven finite non-negative
    /// weights (the last three 0 when left out).
    fn from_str(text: &str) -> std::result::Result<Self, String> {
        let w: Vec<f64> = text
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| format!("{text:?}: {e}"))?;
        let extra = match w.len() {
            4 => [0.0; 3],
            7 => [w[4], w[5], w[6]],
            _ => [f64::NAN; 3],
        };
        if extra.iter().chain(&w).any(|x| !x.is_finite() || *x < 0.0) {
            return Err(format!(
                "{text:?}: expected RGB,SHAPE,COUNT,STAY or RGB,SHAPE,COUNT,STAY,DISTANCE,HEIGHT,WEIGHT, non-negative numbers"
            ));
        }
        Ok(Self {
            rgb: w[0],
            shape: w[1],
            count: w[2],
            stay: w[3],
            distance: extra[0],
            height: extra[1],
            weight: extra[2],
        })
    }
}

/// Kuhn-Munkres on `GeometryCost` between episode e's shuffled (query) and goal (context)
/// components.
pub fn km_geometry(batch: &TokenBatch, e: usize, w: &GeometryCost) -> Vec<Option<usize>> {
    let (q, c) = (side_tokens(batch, e, 1), side_tokens(batch, e, 0));
    let s_p = batch
        .meta
        .as_ref()
        .map_or(POSITION_SCALE, |m| m.position_scale);
    let cost: Vec<f64> = q
        .iter()
        .flat_map(|a| {
            c.iter().map(move |b| {
                let d = |s: usize| (a[s] - b[s]) as f64;
                let rgb = (0..3).map(|c| d(FEATURES + c).powi(2)).sum::<f64>().sqrt();
                let shape: f64 = (3..6).map(|s| d(s).abs()).sum();
                // Slot 23 is ln(count) / 10.
                let mut cost =
                    w.rgb * rgb + w.shape * shape + w.count * (10.0 * d(FEATURES + 3)).abs();
                // The optional terms from the components' own states (the anchor slots).
                if w.distance > 0.0 {
                    let squared: f64 = (0..3).map(|s| d(ANCHOR + s).powi(2)).sum();
                    cost += w.distance * s_p * squared.sqrt();
                }
                if w.height > 0.0 {
                    cost += w.height * s_p * d(ANCHOR + 1).abs();
                }
                if w.weight > 0.0 {
                    cost += w.weight * d(ANCHOR + LOG_WEIGHT).abs();
                }
                cost
            })
        })
        .collect();
    assign_with_stay(&cost, q.len(), c.len(), &vec![w.stay; q.len()])
}

#[cfg(test)]
mod tests {
    use super::{km_geometry, GeometryCost, LOG_WEIGHT};
    use crate::tokens::{TokenBatch, ANCHOR, FEATURES, TOKEN};

    /// One query and two contexts alike in colour, shape and count: context 0 one metre up
    /// and of another weight, context 1 two metres away on the floor, of the query's weight.
    fn alike_but_placed() -> TokenBatch {
        let token = |pos: [f32; 3], log_weight: f32| {
            let mut t = vec![0.0f32; TOKEN];
            for base in [0, ANCHOR] {
                t[base..base + 3].copy_from_slice(&pos);
                t[base + LOG_WEIGHT] = log_weight;
            }
            t[FEATURES..].copy_from_slice(&[0.5, 0.2, 0.1, 0.3]);
            t
        };
        // Token units of s_p = 2 m.
        TokenBatch {
            episodes: 1,
            query_tokens: 1,
            context_tokens: 2,
            query: token([0.0; 3], -1.0),
            context: [token([0.0, 0.5, 0.0], -3.0), token([1.0, 0.0, 0.0], -1.0)].concat(),
            query_mask: vec![1],
            context_mask: vec![1, 1],
            meta: None,
            points: None,
        }
    }

    /// Each optional term decides between otherwise equal partners: the distance term picks
    /// the nearer one (1 m against 2 m), the height term the one at the query's height, the
    /// weight term the one of its weight; a high stay cost makes it move at all.
    #[test]
    fn the_optional_terms_pick_the_partner_they_measure() {
        let b = alike_but_placed();
        let cost = |distance, height, weight| GeometryCost {
            stay: 100.0,
            distance,
            height,
            weight,
            ..GeometryCost::default()
        };
        assert_eq!(km_geometry(&b, 0, &cost(1.0, 0.0, 0.0)), [Some(0)]);
        assert_eq!(km_geometry(&b, 0, &cost(0.0, 1.0, 0.0)), [Some(1)]);
        assert_eq!(km_geometry(&b, 0, &cost(0.0, 0.0, 1.0)), [Some(1)]);
        // 1 m of height at weight 2 outweighs 1 m more of distance at weight 1.
        assert_eq!(km_geometry(&b, 0, &cost(1.0, 2.0, 0.0)), [Some(1)]);
        // A cheap stay wins over any partner that costs more.
        let stay = GeometryCost {
            stay: 0.5,
            ..cost(1.0, 0.0, 0.0)
        };
        assert_eq!(km_geometry(&b, 0, &stay), [None]);
    }

    /// Four weights leave the optional terms off, seven set them; both print back as given,
    /// and any other count, a negative or a non-finite weight is refused.
    #[test]
    fn geometry_costs_parse_with_and_without_the_optional_terms() {
        let four: GeometryCost = "10,1,1,6".parse().unwrap();
        assert_eq!(
            (
                four.rgb,
                four.count,
                four.distance,
                four.height,
                four.weight
            ),
            (10.0, 1.0, 0.0, 0.0, 0.0)
        );
        assert_eq!(four.to_string(), "10,1,1,6");
        let default = GeometryCost::default();
        assert_eq!(default.to_string().parse::<GeometryCost>(), Ok(default));
        let seven: GeometryCost = "10,1,1,6,0.5,2,0.25".parse().unwrap();
        assert_eq!(
            (seven.distance, seven.height, seven.weight),
            (0.5, 2.0, 0.25)
        );
        assert_eq!(seven.to_string(), "10,1,1,6,0.5,2,0.25");
        assert_eq!(seven.to_string().parse::<GeometryCost>(), Ok(seven));
        for bad in [
            "",
            "1",
            "1,2,3",
            "1,2,3,4,5",
            "1,2,3,4,5,6",
            "1,2,3,-4",
            "1,2,3,4,5,6,inf",
            "a,b,c,d",
        ] {
            assert!(bad.parse::<GeometryCost>().is_err(), "{bad:?} accepted");
        }
    }
}
