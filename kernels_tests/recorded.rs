//! Plans from recorded frames (`unshuffle plan`): shipped episodes' frames written as a
//! recording would hold them (no episode.json, no ids.npy), planned, and held against
//! `eval --dump` on the same episode and against the episodes' truth.

use crate::common::*;
use std::path::{Path, PathBuf};
use unshuffle::bridge::SamplerConfig;
use unshuffle::model::Weights;
use unshuffle::perception::pipeline::Scene;
use unshuffle::plan::recorded::{plan_recorded, Additions, PlanFile};
use unshuffle::plan::PlanParams;
use unshuffle::scene::frames::Stage;
use unshuffle::scene::frames::StageFrames;
use unshuffle::sim::episode::Episode;
use unshuffle::sim::frames::render_stage;

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data")
}

/// Writes episode `e`'s two stages into `dir` as a recording: `walkthrough/` and `unshuffle/`
/// without ids, `intrinsics.json` and `openables.json`. Returns the frames.
pub(crate) fn record(e: &Episode, dir: &Path) -> [StageFrames; 2] {
    let frames = [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(e, s, 0.0));
    for (f, stage) in frames.iter().zip([Stage::Walkthrough, Stage::Unshuffle]) {
        let sub = dir.join(stage.dir_name());
        std::fs::create_dir_all(&sub).unwrap();
        f.write(&sub).unwrap();
        std::fs::remove_file(sub.join("ids.npy")).unwrap();
    }
    let json = |v: serde_json::Value| serde_json::to_string(&v).unwrap();
    std::fs::write(
        dir.join("intrinsics.json"),
        json(serde_json::to_value(e.intrinsics).unwrap()),
    )
    .unwrap();
    std::fs::write(
        dir.join("openables.json"),
        json(serde_json::to_value(&e.room.openables).unwrap()),
    )
    .unwrap();
    frames
}

/// `plan` on a shipped episode's frames, its episode.json withheld, makes the moves and
/// openness actions of `eval --dump` on that episode (the same sampler noise: both see it as
/// episode 0), to the last bit.
#[test]
fn plan_on_recorded_frames_makes_the_moves_of_eval_dump() {
    let dir = std::env::temp_dir().join(format!("unshuffle-recorded-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // The first shipped episode with an openness change, so that its action is planned too.
    let (src, e) = Episode::list(&data().join("episodes"))
        .unwrap()
        .into_iter()
        .map(|d| {
            let e = Episode::read(&d).unwrap();
            (d, e)
        })
        .find(|(_, e)| !e.opened.is_empty())
        .expect("a shipped episode with an openness change");
    let rec = dir.join("recording");
    record(&e, &rec);
    let episodes = dir.join("episodes").join(&e.id);
    std::fs::create_dir_all(&episodes).unwrap();
    std::fs::copy(src.join("episode.json"), episodes.join("episode.json")).unwrap();
    let p = |path: &Path| path.to_string_lossy().to_string();
    let weights = p(&data().join("pointer.safetensors"));
    let sampler = ["--sample-steps", "20", "--chains", "4", "--seed", "5"];
    let plan = dir.join("plan.json");
    let mut args = vec!["plan", "--walkthrough"];
    let (w, u, k, o, out) = (
        p(&rec.join("walkthrough")),
        p(&rec.join("unshuffle")),
        p(&rec.join("intrinsics.json")),
        p(&rec.join("openables.json")),
        p(&plan),
    );
    args.extend([&w, "--unshuffle", &u, "--intrinsics", &k, "--openables", &o]);
    args.extend(["--weights", &weights, "--out", &out]);
    args.extend(sampler);
    ok(&args);
    let dump = dir.join("dump");
    let mut args = vec!["eval", "--method", "diffusion", "--weights", &weights];
    let (eps, d) = (p(&dir.join("episodes")), p(&dump));
    args.extend(["--episodes", &eps, "--dump", &d]);
    args.extend(sampler);
    ok(&args);

    let read = |path: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    };
    let planned = read(&plan);
    let dumped = read(
        &dump
            .join("diffusion_pointer")
            .join(format!("{}.json", e.id)),
    );
    let moves = |v: &serde_json::Value| -> Vec<(serde_json::Value, serde_json::Value, f64)> {
        v["moves"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| {
                (
                    m["from"].clone(),
                    m["to"].clone(),
                    m["confidence"].as_f64().unwrap(),
                )
            })
            .collect()
    };
    assert!(!moves(&planned).is_empty(), "{planned}");
    assert_eq!(moves(&planned), moves(&dumped));
    let openness = |v: &serde_json::Value| -> Vec<(serde_json::Value, serde_json::Value)> {
        v["openness"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| (a["at"].clone(), a["openness"].clone()))
            .collect()
    };
    assert!(!openness(&planned).is_empty(), "{planned}");
    assert_eq!(openness(&planned), openness(&dumped));
    assert_eq!(planned["version"], 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A move takes a moved object home when it picks within `RADIUS` of where the object is and
/// puts within `RADIUS` of its goal.
const RADIUS: f64 = 0.3;

/// On six shipped test episodes, at least 70% of the moved objects get a move from within
/// 0.3 m of where they are to within 0.3 m of their goal, from the frames alone, with the
/// openables (as RoomR's `open` action knows them) and without, with the sampler's defaults.
#[test]
fn plans_from_recordings_take_most_moved_objects_home() {
    let dev = cpu();
    let weights = Weights::load(&data().join("pointer.safetensors")).unwrap();
    let dist =
        |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
    let episodes: Vec<Episode> = Episode::list(&data().join("episodes")).unwrap()[..6]
        .iter()
        .map(|d| Episode::read(d).unwrap())
        .collect();
    for with_openables in [true, false] {
        let (mut home, mut moved) = (0, 0);
        for e in &episodes {
            let frames = [Stage::Walkthrough, Stage::Unshuffle].map(|s| {
                let mut f = render_stage(e, s, 0.0);
                f.ids.fill(0);
                f
            });
            let scene = Scene {
                id: "recording",
                intrinsics: &e.intrinsics,
                openables: if with_openables {
                    unshuffle::episodes::scene(e).openables
                } else {
                    Vec::new().into()
                },
            };
            let plan = plan_recorded(
                &dev,
                &weights,
                &scene,
                [&frames[0], &frames[1]],
                Additions::default(),
                SamplerConfig::default(),
                &PlanParams::default(),
            )
            .unwrap();
            let file = PlanFile::of(&plan);
            assert_eq!(
                file.openness.is_empty(),
                !with_openables || e.opened.is_empty()
            );
            for &k in &e.moved {
                let (now, goal) = (e.objects[k].start.center, e.objects[k].goal.center);
                moved += 1;
                home += file
                    .moves
                    .iter()
                    .any(|m| dist(&m.from, &now) <= RADIUS && dist(&m.to, &goal) <= RADIUS)
                    as usize;
            }
        }
        let share = home as f64 / moved as f64;
        eprintln!(
            "openables {with_openables}: {home} of {moved} moved objects taken home ({:.1}%)",
            100.0 * share
        );
        assert!(
            share >= 0.7,
            "openables {with_openables}: {home} of {moved} taken home"
        );
    }
}
