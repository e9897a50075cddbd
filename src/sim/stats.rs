//! Statistics of a set of episodes (`unshuffle gen --stats`) beside RoomR's own.

use super::episode::Episode;
use serde::Serialize;

/// Statistics of a set of episodes (`unshuffle gen --stats`), the figures benchmark v2 holds
/// against RoomR's own episodes (`Stats::rows`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Stats {
    pub episodes: usize,
    /// Pickupable objects per room.
    pub objects_mean: f64,
    pub objects_min: usize,
    pub objects_max: usize,
    pub openables_mean: f64,
    /// Changes (moves and openness changes) per episode, and episodes with 1..=5 of them.
    pub changes_mean: f64,
    pub changes_histogram: [usize; 5],
    pub moves_mean: f64,
    pub openness_changes_per_episode: f64,
    pub episodes_with_openness_change: f64,
    /// Moved objects whose smallest side is under `catalog::FLAT`.
    pub flat_moved_share: f64,
    /// Median distance between a moved object's goal and start centres, metres.
    pub displacement_median: f64,
    pub moves_under_half_metre: f64,
    /// Moved objects whose yaw changed by more than 10 degrees.
    pub yaw_changed_share: f64,
    pub same_receptacle_share: f64,
    /// Flat objects (goal state) coloured within 0.15 (rgb distance) of their surface.
    pub flat_low_contrast_share: f64,
    /// Moved objects, and changed openables, with at least `frames::VISIBLE_PIXELS` pixels in
    /// both stages' frames, over the episodes whose visibility was measured.
    pub visible_both_share: Option<f64>,
    pub opened_visible_both_share: Option<f64>,
    pub visibility_episodes: usize,
}

/// One line of `gen --stats`: our figure beside RoomR's (data/2022 val / test) and the band
/// benchmark v2 must keep.
#[derive(Clone, Debug, Serialize)]
pub struct StatRow {
    pub statistic: &'static str,
    pub ours: f64,
    pub roomr: &'static str,
    pub band: Option<[f64; 2]>,
    pub within: Option<bool>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

impl Stats {
    /// The statistics of `episodes`; `visible[e]`, where given, says per changed object of
    /// episode e (`Episode::changed`: moves, then openables) whether it was seen in both stages.
    pub fn of(episodes: &[Episode], visible: &[Vec<bool>]) -> Self {
        use super::room::is_flat;
        use crate::scene::geometry::angle_between_yaws;
        let n = episodes.len().max(1) as f64;
        let share = |a: usize, b: usize| a as f64 / b.max(1) as f64;
        let counts: Vec<usize> = episodes.iter().map(|e| e.pickupables().count()).collect();
        let (mut hist, mut changes) = ([0usize; 5], 0usize);
        let (mut moves, mut same, mut flat, mut under, mut turned) = (0, 0, 0, 0, 0);
        let (mut openables, mut opened, mut with_opened) = (0, 0, 0);
        let (mut flat_objects, mut low_contrast) = (0, 0);
        let mut distances = Vec::new();
        for e in episodes {
            let n = e.moved.len() + e.opened.len();
            changes += n;
            if (1..=5).contains(&n) {
                hist[n - 1] += 1;
            }
            moves += e.moved.len();
            same += e.same_receptacle.iter().filter(|&&s| s).count();
            openables += e.room.openables.len();
            opened += e.opened.len();
            with_opened += !e.opened.is_empty() as usize;
            for &k in &e.moved {
                let o = &e.objects[k];
                let d = (0..3)
                    .map(|a| (o.goal.center[a] - o.start.center[a]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                distances.push(d);
                under += (d < 0.5) as usize;
                flat += is_flat(o.goal.size) as usize;
                turned += (angle_between_yaws(o.goal.yaw, o.start.yaw) > 10.0) as usize;
            }
            for o in e.objects.iter().filter(|o| o.pickupable) {
                let Some(s) = o
                    .surface
                    .filter(|&s| is_flat(o.goal.size) && s < e.room.surfaces.len())
                else {
                    continue;
                };
                let c = e.room.surface_colour(s);
                let dist = (0..3)
                    .map(|a| (o.colour[a] - c[a]).powi(2))
                    .sum::<f32>()
                    .sqrt();
                flat_objects += 1;
                low_contrast += (dist <= 0.15) as usize;
            }
        }
        let seen = |part: &dyn Fn(&Episode) -> std::ops::Range<usize>| {
            let (mut yes, mut all) = (0, 0);
            for (e, v) in episodes.iter().zip(visible) {
                for &b in v.get(part(e)).unwrap_or_default() {
                    yes += b as usize;
                    all += 1;
                }
            }
            (!visible.is_empty() && all > 0).then(|| share(yes, all))
        };
        Self {
            episodes: episodes.len(),
            objects_mean: counts.iter().sum::<usize>() as f64 / n,
            objects_min: counts.iter().copied().min().unwrap_or(0),
            objects_max: counts.iter().copied().max().unwrap_or(0),
            openables_mean: openables as f64 / n,
            changes_mean: changes as f64 / n,
            changes_histogram: hist,
            moves_mean: moves as f64 / n,
            openness_changes_per_episode: opened as f64 / n,
            episodes_with_openness_change: with_opened as f64 / n,
            flat_moved_share: share(flat, moves),
            displacement_median: median(distances),
            moves_under_half_metre: share(under, moves),
            yaw_changed_share: share(turned, moves),
            same_receptacle_share: share(same, moves),
            flat_low_contrast_share: share(low_contrast, flat_objects),
            visible_both_share: seen(&|e| 0..e.moved.len()),
            opened_visible_both_share: seen(&|e| e.moved.len()..e.moved.len() + e.opened.len()),
            visibility_episodes: visible.len(),
        }
    }

    /// The figures beside RoomR's (benchmark issue's table); bands for rooms, or for houses
    /// only those that houses keep (objects and distances differ there by design).
    pub fn rows(&self, houses: bool) -> Vec<StatRow> {
        let row = |statistic, ours: f64, roomr, band: Option<[f64; 2]>| StatRow {
            statistic,
            ours,
            roomr,
            band,
            within: band.map(|[lo, hi]| ours >= lo && ours <= hi),
        };
        let rooms = |band| (!houses).then_some(band);
        let mut rows = vec![
            row(
                "pickupable objects per room, mean",
                self.objects_mean,
                "11.4 / 12.8 (7-20)",
                rooms([11.0, 13.0]),
            ),
            row(
                "pickupable objects per room, min",
                self.objects_min as f64,
                "7",
                rooms([7.0, 20.0]),
            ),
            row(
                "pickupable objects per room, max",
                self.objects_max as f64,
                "20",
                rooms([7.0, 20.0]),
            ),
            row(
                "openness changes per episode",
                self.openness_changes_per_episode,
                "0.475",
                Some([0.4, 0.55]),
            ),
            row(
                "episodes with an openness change",
                self.episodes_with_openness_change,
                "0.475",
                Some([0.4, 0.55]),
            ),
            row(
                "moved objects with smallest side < 3 cm",
                self.flat_moved_share,
                "0.41 / 0.37",
                Some([0.35, 0.45]),
            ),
            row(
                "displacement of a moved object, median (m)",
                self.displacement_median,
                "1.91 / 2.07",
                rooms([1.8, 2.2]),
            ),
            row(
                "moves under 0.5 m",
                self.moves_under_half_metre,
                "0.18 / 0.16",
                rooms([0.13, 0.20]),
            ),
            row(
                "moved objects turned by > 10 deg",
                self.yaw_changed_share,
                "0.53 / 0.65",
                Some([0.5, 0.65]),
            ),
            row(
                "flat objects within 0.15 rgb of their surface",
                self.flat_low_contrast_share,
                "-",
                Some([0.25, 1.0]),
            ),
            row(
                "changes per episode, mean (uniform 1-5)",
                self.changes_mean,
                "3.0",
                Some([2.8, 3.2]),
            ),
        ];
        if let Some(v) = self.visible_both_share {
            rows.push(row(
                "moved objects seen in both stages",
                v,
                "-",
                rooms([0.97, 1.0]),
            ));
        }
        if let Some(v) = self.opened_visible_both_share {
            rows.push(row("changed openables seen in both stages", v, "-", None));
        }
        rows
    }
}
