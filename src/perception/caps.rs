//! Bounds on perception's work whatever the input (issue 31). A recording whose stages do not
//! agree (all frames given one pose, a wrong convention, unregistered pose noise, depth in the
//! wrong units) differs almost everywhere, and EM over millions of changed points and 256
//! components ran for minutes in gigabytes. Now such a stage is said to look misaligned; a
//! side keeps a regular sample of at most `MAX_CHANGED_POINTS` changed points and its
//! `MAX_CLUSTERS` largest components (`perception::cluster`; the rest count as noise); EM fits
//! a regular sample of a side's points past `MAX_EM_POINTS`; the sampler, whose work grows with
//! the square of the tokens, gets a side's `MAX_TOKENS` largest; and a point is tested for
//! seen-through in at most `MAX_THROUGH_FRAMES` of the other stage's frames.
//! Each is a warning naming the episode. (A recording's frames are bounded before perception:
//! `scene::frames::MAX_STAGE_PIXELS`.)

/// The most changed points a side keeps after differencing (every n-th, in pixel order, past
/// it): a misaligned pair changes millions, and connected components over 8.5 million points
/// a side took 7 s of one thread. A clean episode changes under 20 thousand a side.
pub const MAX_CHANGED_POINTS: usize = 1 << 20;

/// The stride that keeps a side's `points` changed points within `MAX_CHANGED_POINTS` (1: all
/// of them), with a warning when it is over 1.
pub fn changed_stride(id: &str, side: usize, points: usize) -> usize {
    stride_within(id, side, points, MAX_CHANGED_POINTS, "perception keeps")
}

/// The stride that keeps `points` changed points of a side within `cap`, with a warning
/// saying what `then` does when it is over 1.
fn stride_within(id: &str, side: usize, points: usize, cap: usize, then: &str) -> usize {
    let stride = points.div_ceil(cap).max(1);
    if stride > 1 {
        eprintln!(
            "warning: episode {id}: {points} changed points on the {} side, more than \
             {cap}: {then} one in {stride}",
            ["goal", "shuffled"][side]
        );
    }
    stride
}

/// The most changed points of a side EM fits: past it, every n-th (in the order differencing
/// gives them). The 20 shipped test episodes and 60 of the benchmark's test split have at
/// most about 20 thousand a side, clean or at 5 cm of depth noise.
pub const MAX_EM_POINTS: usize = 1 << 16;

/// The most frames of the other stage in which differencing looks for one that saw through a
/// point its nearest frame leaves undecided: past it, every n-th. A misaligned pair leaves
/// nearly every point undecided, and 256 frames made that 28 s of a plan; a RoomR stage has
/// 64 frames, all tested.
pub const MAX_THROUGH_FRAMES: usize = 64;

/// The stride of the frames tested for seen-through among `frames` (1: all of them).
pub fn through_stride(frames: usize) -> usize {
    frames.div_ceil(MAX_THROUGH_FRAMES).max(1)
}

/// Warns when a stage of `frames` frames is tested for seen-through in every n-th alone.
pub fn warn_if_thinned(id: &str, frames: [usize; 2]) {
    for (side, stage) in ["walkthrough", "unshuffle"].iter().enumerate() {
        let stride = through_stride(frames[side]);
        if stride > 1 {
            eprintln!(
                "warning: episode {id}: the {stage} stage has {} frames, more than \
                 {MAX_THROUGH_FRAMES}: differencing looks for views that saw through a point \
                 in every {stride}th",
                frames[side]
            );
        }
    }
}

/// The most components a side keeps (the largest; the rest are noise). A clean episode has
/// under 10; 256 slivers of a misaligned pair made EM's work 256 times a component's.
pub const MAX_CLUSTERS: usize = 64;

/// A stage whose share of changed points is over this looks misaligned with the other (a
/// clean recording changes well under 2%: the moved objects and what they revealed).
pub const MISALIGNED: f64 = 0.25;

/// Warns when a stage's changed points (of its valid ones) are more than `MISALIGNED`.
pub fn warn_if_misaligned(id: &str, changed: [usize; 2], valid: [usize; 2]) {
    for (side, stage) in ["walkthrough", "unshuffle"].iter().enumerate() {
        let share = changed[side] as f64 / valid[side].max(1) as f64;
        if share > MISALIGNED {
            eprintln!(
                "warning: episode {id}: the {stage} stage differs from the other at {:.0}% of \
                 its points (a clean recording: under 2%): the camera poses look misaligned, or \
                 the depth is coarse or not in metres. Poses must be camera-to-world in \
                 AI2-THOR's frame, one per frame, the same convention for both stages; \
                 --register refines poses that are a little off. Perception goes on with the \
                 {MAX_CLUSTERS} largest components and at most {MAX_EM_POINTS} points a side",
                100.0 * share,
            );
        }
    }
}

/// The stride of the sample EM fits of a side's `points` (1: all of them), with a warning
/// when it is over 1.
pub fn em_stride(id: &str, side: usize, points: usize) -> usize {
    stride_within(id, side, points, MAX_EM_POINTS, "EM fits")
}

/// The most tokens (components) a side gives the sampler: a RoomR episode moves at most five
/// objects and changes a few openables, and the shipped test episodes give at most 6 a side.
pub const MAX_TOKENS: usize = 16;

/// `items` (a side's components, in order) cut to the `MAX_TOKENS` of largest `size` (ties:
/// the first), in their order, with a warning when any is dropped.
pub fn largest_tokens<T>(
    id: &str,
    side: usize,
    items: Vec<T>,
    size: impl Fn(&T) -> usize,
) -> Vec<T> {
    if items.len() <= MAX_TOKENS {
        return items;
    }
    let mut by_size: Vec<usize> = (0..items.len()).collect();
    by_size.sort_by_key(|&i| std::cmp::Reverse(size(&items[i])));
    let mut keep = vec![false; items.len()];
    for &i in &by_size[..MAX_TOKENS] {
        keep[i] = true;
    }
    eprintln!(
        "warning: episode {id}: {} components on the {} side, more than {MAX_TOKENS}: the \
         sampler gets the {MAX_TOKENS} largest",
        items.len(),
        ["goal", "shuffled"][side]
    );
    items
        .into_iter()
        .zip(keep)
        .filter_map(|(g, k)| k.then_some(g))
        .collect()
}
