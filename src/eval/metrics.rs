//! The RoomR metrics of SPEC section 8 (the AI2-THOR Rearrangement Challenge's
//! `rearrange/utils.py` and `tasks.py`): per-object pose-difference energy, and per episode
//! Success, Fixed Strict, Misplaced and Energy Remaining; means with 95% bootstrap intervals.

use crate::scene::geometry::{iou_box_3d, OrientedBox};
use crate::sim::episode::Pose;
use serde::{Deserialize, Serialize};

/// IoU below which a pose counts as fully wrong, and the corner distance at which the position
/// energy saturates (the challenge's min_iou and pos_barrier).
const MIN_IOU: f64 = 0.5;
const POS_BARRIER: f64 = 2.0;
/// An openable counts as misplaced when its openness is off by more than this (open_tol).
const OPEN_TOLERANCE: f64 = 0.2;

/// D(goal, cur) of a pickupable object: 0.5 max(1 - IoU / 0.5, 0) + 0.5 e_pos, e_pos = 0 when
/// the boxes overlap, else the smallest distance between a goal and a current corner over 2 m
/// (at most 1).
pub fn energy(goal: &OrientedBox, cur: &OrientedBox) -> f64 {
    let iou = iou_box_3d(goal, cur);
    let iou_energy = (1.0 - iou / MIN_IOU).max(0.0);
    let pos = if iou > 0.0 {
        0.0
    } else {
        let (g, c) = (goal.corners(), cur.corners());
        let min = g
            .iter()
            .flat_map(|a| {
                c.iter()
                    .map(move |b| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>())
            })
            .fold(f64::INFINITY, f64::min)
            .sqrt();
        (min / POS_BARRIER).min(1.0)
    };
    0.5 * iou_energy + 0.5 * pos
}

/// D(goal, cur) of any object: an openable's (poses with openness) is 1 when its openness is
/// off by more than 0.2, else 0; a pickupable's is `energy` of its boxes; a pose that is one
/// kind in the goal and the other now is a broken object, 1.
pub fn object_energy(goal: &Pose, cur: &Pose) -> f64 {
    match (goal.openness, cur.openness) {
        (Some(a), Some(b)) => ((a - b).abs() > OPEN_TOLERANCE) as u8 as f64,
        (None, None) => energy(&goal.oriented_box(), &cur.oriented_box()),
        _ => 1.0,
    }
}

/// One episode's metrics; Misplaced and Energy are `None` where the official code leaves them
/// out (nothing displaced: n0 = 0, or sum S = 0).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub success: f64,
    pub fixed_strict: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub misplaced: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub energy: Option<f64>,
    /// What went wrong, object by object (dumps written before it was counted have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failures: Option<Failures>,
}

/// An episode's failures by kind, objects counted (every object the end pose leaves with a
/// pose-difference energy is in exactly one kind).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Failures {
    /// Displaced pickupables the plan left where the shuffle put them.
    pub left_alone: u32,
    /// Displaced pickupables moved but put more than `NEAR` from their goal (centres).
    pub put_elsewhere: u32,
    /// Displaced pickupables moved to within `NEAR` of their goal but at IoU under 0.5.
    pub near_but_off: u32,
    /// Objects the shuffle left in place that end displaced (pickupables and openables).
    pub disturbed: u32,
    /// Openables the shuffle changed whose openness ends off by more than the tolerance.
    pub openables_not_set_back: u32,
}

/// The distance that tells a near miss from a wrong place, metres (`Failures`).
pub const NEAR: f64 = 0.3;

/// The kinds' names, in the order tables print them (`FailureRates::kinds`).
pub const FAILURE_KINDS: [&str; 5] = [
    "moved objects left alone",
    "put > 0.3 m from goal",
    "within 0.3 m, IoU < 0.5",
    "unmoved objects disturbed",
    "openables not set back",
];

impl Failures {
    /// Sorts every object `score` finds displaced at the end into its kind.
    fn of(goal: &[Pose], start: &[Pose], end: &[Pose], s: &[f64], e: &[f64]) -> Self {
        let mut f = Self::default();
        for k in 0..goal.len() {
            if e[k] == 0.0 {
                continue;
            }
            let count = if s[k] == 0.0 {
                &mut f.disturbed
            } else if goal[k].openness.is_some() {
                &mut f.openables_not_set_back
            } else if end[k] == start[k] {
                &mut f.left_alone
            } else {
                let d2: f64 = (0..3)
                    .map(|a| (end[k].center[a] - goal[k].center[a]).powi(2))
                    .sum();
                if d2 > NEAR * NEAR {
                    &mut f.put_elsewhere
                } else {
                    &mut f.near_but_off
                }
            };
            *count += 1;
        }
        f
    }
}

/// Scores an episode from every object's goal, start and end poses, pickupables and
/// openables alike (RoomR counts both in every metric).
pub fn score(goal: &[Pose], start: &[Pose], end: &[Pose]) -> EpisodeMetrics {
    assert!(
        goal.len() == start.len() && goal.len() == end.len(),
        "every object needs a goal, start and end pose"
    );
    let s: Vec<f64> = goal
        .iter()
        .zip(start)
        .map(|(g, c)| object_energy(g, c))
        .collect();
    let e: Vec<f64> = goal
        .iter()
        .zip(end)
        .map(|(g, c)| object_energy(g, c))
        .collect();
    let n0 = s.iter().filter(|&&v| v > 0.0).count();
    let still = s
        .iter()
        .zip(&e)
        .filter(|(&a, &b)| a > 0.0 && b > 0.0)
        .count();
    let new = s
        .iter()
        .zip(&e)
        .filter(|(&a, &b)| a == 0.0 && b > 0.0)
        .count();
    let (sum_s, sum_e): (f64, f64) = (s.iter().sum(), e.iter().sum());
    let fixed = n0 - still;
    EpisodeMetrics {
        success: (sum_e == 0.0) as u8 as f64,
        fixed_strict: if new > 0 {
            0.0
        } else if n0 == 0 {
            1.0
        } else {
            fixed as f64 / n0 as f64
        },
        misplaced: (n0 > 0).then(|| e.iter().filter(|&&v| v > 0.0).count() as f64 / n0 as f64),
        energy: (sum_s > 0.0).then(|| sum_e / sum_s),
        failures: Some(Failures::of(goal, start, end, &s, &e)),
    }
}

/// A mean with its 95% bootstrap interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Estimate {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
}

/// Mean of `values` and the 2.5% / 97.5% quantiles of 2000 resampled means (seeded: the same
/// values give the same interval).
pub fn bootstrap(values: &[f64], seed: u64) -> Estimate {
    let n = values.len();
    if n == 0 {
        return Estimate {
            mean: f64::NAN,
            lo: f64::NAN,
            hi: f64::NAN,
            n,
        };
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let mut draw = crate::rng::Draw::new(seed, 5);
    let mut means: Vec<f64> = (0..2000)
        .map(|_| (0..n).map(|_| values[draw.index(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    Estimate {
        mean,
        lo: means[50],
        hi: means[1949],
        n,
    }
}

/// Means over episodes of the four metrics (episodes without Misplaced or Energy left out of
/// those two).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Summary {
    pub success: Estimate,
    pub fixed_strict: Estimate,
    pub misplaced: Estimate,
    pub energy: Estimate,
    /// Failures per 100 episodes by kind (`FAILURE_KINDS`' order), with the share of
    /// episodes failed; `None` when some episode's dump has no failures counted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failures: Option<FailureRates>,
}

/// `Summary`'s failures: each kind's objects per 100 episodes, and the failed episodes per
/// 100 (those without Success).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct FailureRates {
    pub failed_episodes: f64,
    pub left_alone: f64,
    pub put_elsewhere: f64,
    pub near_but_off: f64,
    pub disturbed: f64,
    pub openables_not_set_back: f64,
}

impl FailureRates {
    fn of(m: &[EpisodeMetrics]) -> Option<Self> {
        let f: Vec<Failures> = m.iter().map(|e| e.failures).collect::<Option<_>>()?;
        let per_100 = |k: fn(&Failures) -> u32| {
            100.0 * f.iter().map(|x| k(x) as f64).sum::<f64>() / f.len().max(1) as f64
        };
        let failed = m.iter().filter(|e| e.success == 0.0).count();
        Some(Self {
            failed_episodes: 100.0 * failed as f64 / m.len().max(1) as f64,
            left_alone: per_100(|x| x.left_alone),
            put_elsewhere: per_100(|x| x.put_elsewhere),
            near_but_off: per_100(|x| x.near_but_off),
            disturbed: per_100(|x| x.disturbed),
            openables_not_set_back: per_100(|x| x.openables_not_set_back),
        })
    }

    /// The kinds' rates in `FAILURE_KINDS`' order.
    pub fn kinds(&self) -> [f64; 5] {
        [
            self.left_alone,
            self.put_elsewhere,
            self.near_but_off,
            self.disturbed,
            self.openables_not_set_back,
        ]
    }
}

impl Summary {
    pub fn of(m: &[EpisodeMetrics]) -> Self {
        let pick = |f: &dyn Fn(&EpisodeMetrics) -> Option<f64>| -> Vec<f64> {
            m.iter().filter_map(f).collect()
        };
        Self {
            success: bootstrap(&pick(&|e| Some(e.success)), 1),
            fixed_strict: bootstrap(&pick(&|e| Some(e.fixed_strict)), 2),
            misplaced: bootstrap(&pick(&|e| e.misplaced), 3),
            energy: bootstrap(&pick(&|e| e.energy), 4),
            failures: FailureRates::of(m),
        }
    }
}

/// The paired differences `a - b` of Success and Fixed Strict over the same episodes (in the
/// same order), with bootstrap intervals of the per-episode differences: tighter than comparing
/// two rows' intervals, since both methods face the same hard and easy episodes.
pub fn paired(a: &[EpisodeMetrics], b: &[EpisodeMetrics]) -> [Estimate; 2] {
    assert_eq!(a.len(), b.len(), "paired metrics need the same episodes");
    let diff = |f: fn(&EpisodeMetrics) -> f64| -> Vec<f64> {
        a.iter().zip(b).map(|(x, y)| f(x) - f(y)).collect()
    };
    [
        bootstrap(&diff(|e| e.success), 6),
        bootstrap(&diff(|e| e.fixed_strict), 7),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paired_differences_of_equal_and_shifted_methods() {
        let m = |success: f64, fixed_strict: f64| EpisodeMetrics {
            success,
            fixed_strict,
            misplaced: None,
            energy: None,
            failures: None,
        };
        let a: Vec<_> = (0..50).map(|i| m((i % 3 == 0) as u8 as f64, 0.5)).collect();
        let same = paired(&a, &a);
        assert!(same
            .iter()
            .all(|e| e.mean == 0.0 && e.lo == 0.0 && e.hi == 0.0));
        // b fails 5 of a's successes: Success -0.1 exactly, and the interval must contain it
        // and exclude zero (every resample's difference is >= 0, most > 0).
        let mut b = a.clone();
        for e in b.iter_mut().filter(|e| e.success == 1.0).take(5) {
            e.success = 0.0;
        }
        let [s, f] = paired(&a, &b);
        assert!((s.mean - 0.1).abs() < 1e-12 && s.lo <= 0.1 && s.hi >= 0.1 && s.lo > 0.0);
        assert_eq!((f.mean, f.lo, f.hi), (0.0, 0.0, 0.0));
    }

    fn cube_box(x: f64, z: f64) -> OrientedBox {
        OrientedBox {
            center: [x, 0.05, z],
            yaw: 0.0,
            size: [0.1, 0.1, 0.1],
        }
    }

    fn cube(x: f64, z: f64) -> Pose {
        Pose::from(&cube_box(x, z))
    }

    /// Every object the end leaves displaced is counted in exactly one kind: a moved object
    /// left alone, put 1 m off, put 0.15 m off (no overlap), an unmoved cube and an unmoved
    /// drawer disturbed, a drawer left open; a fixed object is in none.
    #[test]
    fn failures_sort_each_displaced_object_into_one_kind() {
        let drawer = |o: f64| Pose::openable(&cube_box(5.0, 0.0), o);
        let goal = [
            cube(0.0, 0.0),
            cube(0.0, 2.0),
            cube(0.0, 4.0),
            cube(3.0, 0.0),
            cube(0.0, 6.0),
            drawer(0.0),
            drawer(0.0),
        ];
        let start = [
            cube(1.0, 0.0),
            cube(1.0, 2.0),
            cube(1.0, 4.0),
            cube(3.0, 0.0),
            cube(1.0, 6.0),
            drawer(0.8),
            drawer(0.0),
        ];
        let end = [
            cube(1.0, 0.0),
            cube(0.0, 3.0),
            cube(0.15, 4.0),
            cube(3.5, 0.0),
            cube(0.0, 6.0),
            drawer(0.8),
            drawer(0.9),
        ];
        let m = score(&goal, &start, &end);
        let f = m.failures.unwrap();
        let want = Failures {
            left_alone: 1,
            put_elsewhere: 1,
            near_but_off: 1,
            disturbed: 2,
            openables_not_set_back: 1,
        };
        assert_eq!(f, want);
        assert_eq!(m.success, 0.0);
        // Per 100 episodes: this one and a perfect one.
        let perfect = score(&goal, &start, &goal);
        assert_eq!(perfect.failures, Some(Failures::default()));
        let r = Summary::of(&[m, perfect]).failures.unwrap();
        assert_eq!(r.kinds(), [50.0, 50.0, 50.0, 100.0, 50.0]);
        assert_eq!(r.failed_episodes, 50.0);
        // A dump without counts leaves the rates out rather than counting it as no failure.
        let old = EpisodeMetrics {
            failures: None,
            ..perfect
        };
        assert!(Summary::of(&[m, old]).failures.is_none());
    }

    /// A drawer left open (0.8 vs goal 0) is misplaced; 0.15 off is within tolerance; it
    /// counts in every metric beside the pickupables.
    #[test]
    fn openables_count_by_their_openness() {
        let drawer = |o: f64| Pose::openable(&cube_box(5.0, 0.0), o);
        assert_eq!(object_energy(&drawer(0.0), &drawer(0.8)), 1.0);
        assert_eq!(object_energy(&drawer(0.0), &drawer(0.15)), 0.0);
        assert_eq!(object_energy(&drawer(0.6), &drawer(0.35)), 1.0);
        let goal = [cube(0.0, 0.0), drawer(0.0)];
        let start = [cube(1.0, 0.0), drawer(0.8)];
        // The object put back, the drawer left open: not a success, fixed 1 of 2.
        let m = score(&goal, &start, &[cube(0.0, 0.0), drawer(0.8)]);
        assert_eq!(
            (m.success, m.fixed_strict, m.misplaced),
            (0.0, 0.5, Some(0.5))
        );
        // Both restored (the drawer within 0.2): success.
        let m = score(&goal, &start, &[cube(0.0, 0.0), drawer(0.1)]);
        assert_eq!(
            (m.success, m.fixed_strict, m.misplaced),
            (1.0, 1.0, Some(0.0))
        );
        // Opening a drawer that was fine is a new misplacement: fixed strict 0.
        let m = score(
            &goal,
            &[cube(1.0, 0.0), drawer(0.0)],
            &[cube(0.0, 0.0), drawer(0.9)],
        );
        assert_eq!(m.fixed_strict, 0.0);
        // Energy remaining counts the openable's 1 against the pickupable's start energy.
        let m = score(&goal, &start, &[cube(1.0, 0.0), drawer(0.0)]);
        let s0 = object_energy(&goal[0], &start[0]);
        assert!((m.energy.unwrap() - s0 / (s0 + 1.0)).abs() < 1e-12);
    }

    #[test]
    fn metrics_of_hand_made_episodes() {
        let goal = [cube(0.0, 0.0), cube(1.0, 0.0), cube(2.0, 0.0)];
        // Nothing displaced: success, fixed strict 1, misplaced and energy omitted.
        let m = score(&goal, &goal, &goal);
        assert_eq!(
            m,
            EpisodeMetrics {
                success: 1.0,
                fixed_strict: 1.0,
                misplaced: None,
                energy: None,
                failures: Some(Failures::default()),
            }
        );
        // Two displaced.
        let start = [cube(0.5, 0.5), cube(1.0, 0.0), cube(2.0, 1.5)];
        // A perfect plan.
        let m = score(&goal, &start, &goal);
        assert_eq!(
            (m.success, m.fixed_strict, m.misplaced, m.energy),
            (1.0, 1.0, Some(0.0), Some(0.0))
        );
        // Leaving everything: misplaced 1, energy 1.
        let m = score(&goal, &start, &start);
        assert_eq!(
            (m.success, m.fixed_strict, m.misplaced, m.energy),
            (0.0, 0.0, Some(1.0), Some(1.0))
        );
        // Fixing one of the two but moving an object that was not shuffled: fixed strict 0.
        let end = [cube(0.0, 0.0), cube(1.3, 0.4), cube(2.0, 1.5)];
        let m = score(&goal, &start, &end);
        assert_eq!((m.success, m.fixed_strict), (0.0, 0.0));
        assert_eq!(m.misplaced, Some(1.0));
        // Fixing one of two, touching nothing else: fixed strict 1/2.
        let end = [cube(0.0, 0.0), cube(1.0, 0.0), cube(2.0, 1.5)];
        assert_eq!(score(&goal, &start, &end).fixed_strict, 0.5);
        // Energy: a 0.5 m corner gap is 0.5 + 0.5 * 0.4 / 2 (boxes 0.1 wide).
        let d = energy(&cube_box(0.0, 0.0), &cube_box(0.5, 0.0));
        assert!((d - (0.5 + 0.5 * 0.4 / 2.0)).abs() < 1e-12, "{d}");
        assert!(energy(&cube_box(0.0, 0.0), &cube_box(0.0, 0.005)) == 0.0);
    }

    #[test]
    fn bootstrap_intervals_cover_the_mean() {
        let v: Vec<f64> = (0..100).map(|i| (i % 3 == 0) as u8 as f64).collect();
        let e = bootstrap(&v, 7);
        assert!((e.mean - 0.34).abs() < 1e-12 && e.lo < e.mean && e.mean < e.hi);
        assert!(e.hi - e.lo > 0.1 && e.hi - e.lo < 0.25, "{e:?}");
        assert_eq!(e, bootstrap(&v, 7));
    }
}
