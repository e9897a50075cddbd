//! Perception's quality against the simulator's ground truth: what `perceive` prints, and what
//! the README's perception tables are made of.

// Sides and axes index several parallel arrays by one loop variable.
#![allow(clippy::needless_range_loop)]

use crate::perception::pipeline::Perceived;
use crate::sim::episode::Episode;
use crate::sim::room::is_flat;

/// Perception quality against the simulator's ground truth (`perceive`'s summary).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Quality {
    pub episodes: usize,
    pub moved_objects: usize,
    /// Mean token-bearing components per episode, goal side and shuffled side.
    pub components: [f64; 2],
    /// Share of moved objects with a component (majority id) on each side, and on both.
    pub recall: [f64; 2],
    pub recall_both: f64,
    /// Moved objects seen in both stages (at least `frames::VISIBLE_PIXELS` pixels of their id
    /// in each stage's frames, as `gen --stats` counts them): what can be found.
    pub findable: usize,
    /// Of those, found on both sides; and of the flat ones (smallest side under 3 cm).
    pub recall_findable: f64,
    pub findable_flat: usize,
    pub recall_flat: f64,
    /// Changed openables seen in both stages, and the share of them with a recognised action
    /// that the executor's rule (`Room::openable_at`) takes to that openable and that sets it
    /// within RoomR's 0.2 of its goal openness.
    pub findable_openables: usize,
    pub openness_recall: f64,
    /// Recognised actions per episode that act on no openable or on one that did not change.
    pub openness_spurious_per_episode: f64,
    /// Components whose majority points belong to no changed object of that side (moved or
    /// opened), per episode.
    pub spurious_per_episode: f64,
    /// Mean distance from a found moved object's component mean to its true centre (goal pose
    /// on the goal side, start pose on the shuffled side), metres.
    pub mean_error: [f64; 2],
    /// Components without a token (emptied or no hard point), per episode.
    pub dropped_per_episode: f64,
    pub noise_components_per_episode: f64,
    /// Components recognised as openables' parts (both sides), per episode.
    pub openable_components_per_episode: f64,
    /// Per category of findable moved objects: (findable, found on both sides).
    pub by_category: std::collections::BTreeMap<String, [usize; 2]>,
}

impl Quality {
    /// `seen[e]`, where given, says per changed object of episode e (`Episode::changed`: moves,
    /// then openables) whether it was seen in both stages; without it everything counts.
    pub fn of(
        episodes: &[Episode],
        perceived: &[Perceived],
        seen: &[Vec<bool>],
        observed_noise: usize,
        openable_components: usize,
    ) -> Self {
        let n = episodes.len().max(1) as f64;
        let share = |a: usize, b: usize| a as f64 / b.max(1) as f64;
        let (mut found, mut both, mut spurious, mut moved) = ([0usize; 2], 0, 0, 0);
        let (mut err, mut comps, mut dropped) = ([0.0f64; 2], [0usize; 2], 0);
        let (mut findable, mut found_findable, mut flat, mut found_flat) = (0, 0, 0, 0);
        let (mut openables, mut found_openables, mut false_openness) = (0, 0, 0);
        let mut by_category = std::collections::BTreeMap::new();
        for (ei, (e, p)) in episodes.iter().zip(perceived).enumerate() {
            dropped += p.dropped;
            let changed: Vec<usize> = e.changed().collect();
            let seen_here = |i: usize| seen.get(ei).and_then(|v| v.get(i)).copied().unwrap_or(true);
            let on_side = |side: usize, k: usize| {
                let id = k as u32 + 1;
                p.sides[side]
                    .iter()
                    .filter(|g| g.majority_id() == id)
                    .max_by_key(|g| g.count_of(id))
            };
            for side in 0..2 {
                comps[side] += p.sides[side].len();
                spurious += p.sides[side]
                    .iter()
                    .filter(|g| {
                        let id = g.majority_id();
                        id == 0 || !changed.contains(&(id as usize - 1))
                    })
                    .count();
            }
            for (i, &k) in e.moved.iter().enumerate() {
                moved += 1;
                let mut on = [false; 2];
                for side in 0..2 {
                    if let Some(g) = on_side(side, k) {
                        on[side] = true;
                        found[side] += 1;
                        let truth = if side == 0 {
                            &e.objects[k].goal
                        } else {
                            &e.objects[k].start
                        };
                        err[side] += (0..3)
                            .map(|a| (g.mean[a] - truth.center[a]).powi(2))
                            .sum::<f64>()
                            .sqrt();
                    }
                }
                let hit = on[0] && on[1];
                both += hit as usize;
                if seen_here(i) {
                    findable += 1;
                    found_findable += hit as usize;
                    let is_flat = is_flat(e.objects[k].goal.size);
                    flat += is_flat as usize;
                    found_flat += (is_flat && hit) as usize;
                    let c: &mut [usize; 2] = by_category
                        .entry(e.objects[k].category.clone())
                        .or_default();
                    c[0] += 1;
                    c[1] += hit as usize;
                }
            }
            // The objects the recognised actions act on, with the openness they set.
            let acted: Vec<(Option<usize>, f64)> = p
                .openness
                .iter()
                .map(|a| {
                    let j = e.room.openable_at(a.at);
                    let k = j.and_then(|j| e.objects.iter().position(|o| o.openable == Some(j)));
                    (k, a.openness)
                })
                .collect();
            false_openness += acted
                .iter()
                .filter(|(k, _)| k.is_none_or(|k| !e.opened.contains(&k)))
                .count();
            for (i, &k) in e.opened.iter().enumerate() {
                if seen_here(e.moved.len() + i) {
                    openables += 1;
                    let goal = e.objects[k].goal.openness.unwrap_or(0.0);
                    found_openables += acted
                        .iter()
                        .any(|&(a, o)| a == Some(k) && (o - goal).abs() <= 0.2)
                        as usize;
                }
            }
        }
        Self {
            episodes: episodes.len(),
            moved_objects: moved,
            components: comps.map(|c| c as f64 / n),
            recall: found.map(|f| share(f, moved)),
            recall_both: share(both, moved),
            findable,
            recall_findable: share(found_findable, findable),
            findable_flat: flat,
            recall_flat: share(found_flat, flat),
            findable_openables: openables,
            openness_recall: share(found_openables, openables),
            openness_spurious_per_episode: false_openness as f64 / n,
            spurious_per_episode: spurious as f64 / n,
            mean_error: [0, 1].map(|s| err[s] / found[s].max(1) as f64),
            dropped_per_episode: dropped as f64 / n,
            noise_components_per_episode: observed_noise as f64 / n,
            openable_components_per_episode: openable_components as f64 / n,
            by_category,
        }
    }
}
