//! The training pairs' labels (SPEC section 5): each query component's partner, found from the
//! simulator's object ids, and the goal-side state it should denoise to. Recorded frames carry
//! no ids, so only simulator episodes make training data.

use crate::perception::pipeline::{Gaussian, Perceived};
use crate::tokens::{state, TokenBatch, TokenDataset, POSITION_SCALE, STATE};

/// The training partner of query (shuffled-side) component `u`: the goal-side component
/// holding the most points of u's majority object id (the lower index on ties), or `None`
/// (u pairs with itself) for background or an object the goal side does not hold.
pub fn partner(u: &Gaussian, goal: &[Gaussian]) -> Option<usize> {
    let id = u.majority_id();
    if id == 0 {
        return None;
    }
    goal.iter()
        .enumerate()
        .fold(None, |best: Option<(usize, usize)>, (j, w)| {
            let n = w.count_of(id);
            match best {
                Some((_, b)) if b >= n => best,
                _ if n > 0 => Some((j, n)),
                _ => best,
            }
        })
        .map(|(j, _)| j)
}

/// The training set of `batch`, the tokens `perception::pipeline::tokens` made of `perceived`:
/// per query token its partner (-1: none, it pairs with itself) and its target state (the
/// partner's, else its own).
pub fn label(perceived: &[Perceived], batch: TokenBatch) -> TokenDataset {
    assert_eq!(
        perceived.len(),
        batch.episodes,
        "the tokens of these episodes"
    );
    let nq = batch.query_tokens;
    let mut target = vec![0.0; batch.episodes * nq * STATE];
    let mut pair = vec![-1; batch.episodes * nq];
    for (e, ep) in perceived.iter().enumerate() {
        let of = |g: &Gaussian| state(g.weight, g.mean, &g.covariance, ep.centre, POSITION_SCALE);
        for (i, g) in ep.sides[1].iter().enumerate() {
            let p = partner(g, &ep.sides[0]);
            pair[e * nq + i] = p.map_or(-1, |j| j as i32);
            let t = p.map_or_else(|| of(g), |j| of(&ep.sides[0][j]));
            target[(e * nq + i) * STATE..][..STATE].copy_from_slice(&t);
        }
    }
    TokenDataset {
        batch,
        target,
        pair,
    }
}
