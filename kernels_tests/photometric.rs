//! Photometric changes between the stages (`perception::photometric`): the gain and colour
//! threshold estimated where both stages agree, on rendered episodes with the `eval`
//! conditions' exposure and colour noise.

use unshuffle::episodes::condition::Condition;
use unshuffle::episodes::scene;
use unshuffle::perception::difference::DiffParams;
use unshuffle::perception::photometric::estimate;
use unshuffle::perception::pipeline::{observe, Settings};
use unshuffle::scene::camera::Intrinsics;
use unshuffle::scene::frames::{Stage, StageFrames};
use unshuffle::sim::episode::{Episode, Split};
use unshuffle::sim::frames::render_stage;
use unshuffle::Device;

fn stages(e: &Episode, condition: &str) -> [StageFrames; 2] {
    let c: Condition = condition.parse().unwrap();
    [Stage::Walkthrough, Stage::Unshuffle].map(|s| {
        let mut f = render_stage(e, s, 0.0);
        c.photometric(e, s, &mut f);
        f
    })
}

fn estimated(e: &Episode, f: &[StageFrames; 2]) -> unshuffle::perception::photometric::Photometric {
    estimate(
        [&f[0], &f[1]],
        [&f[0].poses, &f[1].poses],
        &e.intrinsics,
        &DiffParams::default(),
    )
}

/// Clean frames: gain 1 and the settings' threshold (the renderer's colours are exact). A
/// 0.8x darker unshuffle stage: a gain of 1/0.8 on every channel, within 2%. Colour noise of
/// 20 levels: gain about 1, the threshold raised above 0.02 to cover the noise.
#[test]
fn gain_and_threshold_follow_exposure_and_noise() {
    let e = Episode::generate(Split::Val, 2, 0, false, Intrinsics::with_fov(64, 64, 90.0));
    let clean = estimated(&e, &stages(&e, "clean"));
    assert!(clean.pairs > 5000, "{clean:?}");
    assert_eq!(clean.gain, [1.0; 3]);
    assert_eq!(clean.colour, DiffParams::default().colour);
    let dark = estimated(&e, &stages(&e, "exposure=0.8"));
    for g in dark.gain {
        assert!((g - 1.25).abs() < 0.025, "{dark:?}");
    }
    assert!(dark.colour < 0.05, "{dark:?}");
    let noisy = estimated(&e, &stages(&e, "colour-noise=20"));
    for g in noisy.gain {
        assert!((g - 1.0).abs() < 0.03, "{noisy:?}");
    }
    // Two stages of uniform noise on -20..=20: per channel a difference of sd 16.7 levels.
    assert!((0.08..0.3).contains(&noisy.colour), "{noisy:?}");
}

/// A darker unshuffle stage makes every surface a colour change without the correction, and
/// the clean scene's handful of components with it.
#[test]
fn a_darker_walk_perceives_as_the_clean_one_with_the_correction() {
    let dev = Device::cpu();
    let e = Episode::generate(Split::Val, 2, 0, false, Intrinsics::with_fov(64, 64, 90.0));
    let changed = |condition: &str, photometric: bool| {
        let f = stages(&e, condition);
        let s = Settings {
            photometric,
            ..Settings::default()
        };
        let o = observe(&dev, &scene(&e), [&f[0], &f[1]], &s).unwrap();
        o.sides.map(|s| s.xyz.len())
    };
    let clean = changed("clean", false);
    assert_eq!(
        changed("clean", true),
        clean,
        "clean frames are left as they are"
    );
    let dark = changed("exposure=0.8", false);
    let fixed = changed("exposure=0.8", true);
    for side in 0..2 {
        assert!(
            dark[side] > 5 * clean[side].max(100),
            "{dark:?} vs {clean:?}"
        );
        let (a, b) = (fixed[side] as f64, clean[side] as f64);
        assert!((a - b).abs() <= 0.25 * b + 50.0, "{fixed:?} vs {clean:?}");
    }
}
