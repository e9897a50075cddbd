//! `unshuffle view`: an episode's perception and plans as one self-contained HTML page (plain
//! WebGL2, no network, no server): both stages' fused clouds, the change components with their
//! 1 and 2 sigma ellipsoids, every plan's moves and openness actions, and with a simulator
//! episode the true moves and every object's status under each plan. [`View`] is what the page
//! draws; [`build`] makes one from an episode, an `eval --dump` or a recording.

pub mod build;

use crate::error::{Error, Result};
use crate::eval::metrics::EpisodeMetrics;
use crate::perception::fuse::Cloud;
use base64::Engine;
use serde::Serialize;

/// Points drawn of both stages together unless told otherwise: a shipped episode's page stays
/// near 2.5 MB and draws in well under a second in a software-rendered browser.
pub const DEFAULT_POINTS: usize = 200_000;

/// The most points a page may be asked for (a 12 MB page holds about a million).
pub const MAX_POINTS: usize = 5_000_000;

/// The page format version: the viewer script reads this shape.
pub const VIEW_VERSION: u32 = 1;

/// Farther than this from the scene's centre a coordinate is refused, metres (rooms and houses
/// are under 50 m; a recording's depth is at most 100 m).
pub const MAX_EXTENT: f64 = 1000.0;

/// Everything the page draws.
#[derive(Clone, Debug, Serialize)]
pub struct View {
    pub version: u32,
    pub title: String,
    /// What the page was made from, and what it leaves out.
    pub notes: Vec<String>,
    /// The scene centre: every coordinate is drawn relative to it.
    pub centre: [f64; 3],
    /// The walkthrough's and the unshuffle stage's clouds.
    pub clouds: Vec<CloudView>,
    /// The change components of the goal side (0) and the shuffled side (1).
    pub components: [Vec<ComponentView>; 2],
    pub plans: Vec<PlanView>,
    /// The episode's objects (empty for a recording, which has no ground truth).
    pub objects: Vec<ObjectView>,
}

/// A subsampled cloud: positions as i16 multiples of `scale` metres from `origin`, and 8-bit
/// colours, base64-encoded little-endian.
#[derive(Clone, Debug, Serialize)]
pub struct CloudView {
    pub name: String,
    pub points: usize,
    /// Points the stage's fused cloud had before subsampling.
    pub fused: usize,
    pub origin: [f64; 3],
    pub scale: f64,
    /// The largest distance of a point from `origin`, metres.
    pub radius: f64,
    pub xyz: String,
    pub rgb: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct ComponentView {
    pub mean: [f64; 3],
    pub covariance: [[f64; 3]; 3],
    pub rgb: [f64; 3],
    pub weight: f64,
    pub points: usize,
    /// The object most of its points belong to, where the frames carry ids.
    pub object: Option<String>,
}

/// One method's plan of the episode.
#[derive(Clone, Debug, Serialize)]
pub struct PlanView {
    pub name: String,
    pub moves: Vec<MoveView>,
    pub openness: Vec<ActionView>,
    /// Every prediction that leaves its component's place (the matched pairs).
    pub pairs: Vec<PairView>,
    pub metrics: Option<EpisodeMetrics>,
    /// Each episode object's end under this plan (in `View::objects`' order).
    pub objects: Vec<ObjectEnd>,
}

#[derive(Clone, Debug, Serialize)]
pub struct MoveView {
    pub from: [f64; 3],
    pub to: [f64; 3],
    pub confidence: f64,
    pub agreement: f64,
    /// The object the move picked (a simulator episode's execution), if any.
    pub object: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ActionView {
    pub at: [f64; 3],
    pub openness: f64,
    pub object: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct PairView {
    pub from: [f64; 3],
    pub to: [f64; 3],
}

/// A box by its centre and its 8 corners (corner i has local signs bit 0: x, 1: y, 2: z).
#[derive(Clone, Debug, Serialize)]
pub struct BoxView {
    pub center: [f64; 3],
    pub corners: [[f64; 3]; 8],
}

#[derive(Clone, Debug, Serialize)]
pub struct ObjectView {
    pub name: String,
    pub category: String,
    pub pickupable: bool,
    /// The shuffle displaced it (a pickupable moved or an openable's openness changed).
    pub moved: bool,
    pub goal: BoxView,
    pub start: BoxView,
    pub goal_openness: Option<f64>,
    pub start_openness: Option<f64>,
}

/// What a plan left an object: its end box, its status and its IoU with its goal box.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectEnd {
    pub center: [f64; 3],
    pub corners: [[f64; 3]; 8],
    pub openness: Option<f64>,
    pub status: Status,
    pub iou: f64,
}

/// An object's status after a plan, from its pose-difference energies (SPEC section 8).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Displaced by the shuffle, back at its goal.
    Fixed,
    /// Displaced by the shuffle and still (or again) off its goal.
    Misplaced,
    /// Left in place by the shuffle, displaced by the plan.
    #[serde(rename = "wrongly moved")]
    WronglyMoved,
    /// Left in place by both.
    #[serde(rename = "in place")]
    InPlace,
}

impl Status {
    /// From the energies of the start and end poses against the goal.
    pub fn of(start_energy: f64, end_energy: f64) -> Self {
        match (start_energy > 0.0, end_energy > 0.0) {
            (true, false) => Status::Fixed,
            (true, true) => Status::Misplaced,
            (false, true) => Status::WronglyMoved,
            (false, false) => Status::InPlace,
        }
    }
}

/// `cloud` subsampled to at most `budget` points: one point per 1 cm voxel (the first in the
/// cloud's order), then `budget` of those evenly spaced in that order (all of them when there
/// are fewer); positions quantised to i16 steps from `origin`.
pub fn cloud_view(name: &str, cloud: &Cloud, origin: [f64; 3], budget: usize) -> CloudView {
    let mut seen = std::collections::HashSet::with_capacity(cloud.xyz.len() / 4);
    let kept: Vec<usize> = (0..cloud.xyz.len())
        .filter(|&i| {
            let key = cloud.xyz[i].map(|v| (v * 100.0).floor() as i32);
            seen.insert(key)
        })
        .collect();
    let n = budget.min(kept.len());
    let picked: Vec<usize> = (0..n).map(|i| kept[i * kept.len() / n]).collect();
    let offset =
        |i: usize| std::array::from_fn::<f64, 3, _>(|a| cloud.xyz[i][a] as f64 - origin[a]);
    let radius = picked
        .iter()
        .map(|&i| offset(i).iter().map(|v| v * v).sum::<f64>().sqrt())
        .fold(0.0, f64::max);
    // The farthest coordinate maps to +-32767 steps (a step of at least 0.1 mm; under 1 mm
    // for anything within 32 m of the origin).
    let extent = picked
        .iter()
        .flat_map(|&i| offset(i))
        .fold(0.0f64, |m, v| m.max(v.abs()));
    let scale = (extent / 32767.0).max(1e-4);
    let mut xyz = Vec::with_capacity(picked.len() * 6);
    let mut rgb = Vec::with_capacity(picked.len() * 3);
    for &i in &picked {
        for v in offset(i) {
            xyz.extend_from_slice(&((v / scale).round() as i16).to_le_bytes());
        }
        rgb.extend_from_slice(&cloud.rgb[i]);
    }
    let b64 = base64::engine::general_purpose::STANDARD;
    CloudView {
        name: name.to_string(),
        points: picked.len(),
        fused: cloud.xyz.len(),
        origin,
        scale,
        radius,
        xyz: b64.encode(xyz),
        rgb: b64.encode(rgb),
    }
}

/// Finite and within `MAX_EXTENT` of the centre, or an error naming `what`.
fn check_point(what: &str, p: &[f64; 3], centre: &[f64; 3]) -> std::result::Result<(), String> {
    if p.iter()
        .zip(centre)
        .all(|(v, c)| v.is_finite() && (v - c).abs() <= MAX_EXTENT)
    {
        Ok(())
    } else {
        Err(format!(
            "{what} is at {p:?}: not finite, or more than {MAX_EXTENT} m from the scene's centre"
        ))
    }
}

/// Finite, within 1e6 m^2 and with a Cholesky factor (what the page draws an ellipsoid from).
fn positive_definite(m: &[[f64; 3]; 3]) -> bool {
    if !m.iter().flatten().all(|v| v.is_finite() && v.abs() <= 1e6) {
        return false;
    }
    let mut l = [[0.0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let s = m[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return false;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    true
}

fn check_unit(what: &str, v: f64) -> std::result::Result<(), String> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(format!("{what} is {v}: not in [0, 1]"))
    }
}

impl View {
    /// Every number the page draws is finite and in range: a page is never made of NaN.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let c = &self.centre;
        if !c.iter().all(|v| v.is_finite()) {
            return Err(format!("the scene centre {c:?} is not finite"));
        }
        for cloud in &self.clouds {
            if !(cloud.scale.is_finite() && cloud.radius.is_finite() && cloud.radius <= MAX_EXTENT)
            {
                return Err(format!(
                    "{}: points {} m from the scene's centre (at most {MAX_EXTENT} m)",
                    cloud.name, cloud.radius
                ));
            }
            check_point(&format!("{}'s origin", cloud.name), &cloud.origin, c)?;
        }
        for (s, side) in self.components.iter().enumerate() {
            for (i, g) in side.iter().enumerate() {
                let what = format!("side {s}'s component {i}");
                check_point(&format!("{what}'s mean"), &g.mean, c)?;
                if !positive_definite(&g.covariance) {
                    return Err(format!(
                        "{what}'s covariance {:?} is not a finite positive definite matrix",
                        g.covariance
                    ));
                }
                check_unit(&format!("{what}'s weight"), g.weight)?;
                for v in g.rgb {
                    check_unit(&format!("{what}'s colour"), v)?;
                }
            }
        }
        for p in &self.plans {
            for (i, m) in p.moves.iter().enumerate() {
                let what = format!("{}: move {}", p.name, i + 1);
                check_point(&format!("{what}'s from"), &m.from, c)?;
                check_point(&format!("{what}'s to"), &m.to, c)?;
                check_unit(&format!("{what}'s confidence"), m.confidence)?;
                check_unit(&format!("{what}'s agreement"), m.agreement)?;
            }
            for (i, a) in p.openness.iter().enumerate() {
                let what = format!("{}: openness action {}", p.name, i + 1);
                check_point(&what, &a.at, c)?;
                check_unit(&format!("{what}'s openness"), a.openness)?;
            }
            for q in &p.pairs {
                check_point(&format!("{}: a prediction", p.name), &q.to, c)?;
                check_point(&format!("{}: a prediction", p.name), &q.from, c)?;
            }
            if !p.objects.is_empty() && p.objects.len() != self.objects.len() {
                return Err(format!(
                    "{}: {} object ends for {} objects",
                    p.name,
                    p.objects.len(),
                    self.objects.len()
                ));
            }
            for (o, end) in self.objects.iter().zip(&p.objects) {
                let what = format!("{}: {}'s end", p.name, o.name);
                for corner in end.corners.iter().chain([&end.center]) {
                    check_point(&format!("{what} box"), corner, c)?;
                }
                check_unit(&format!("{what} IoU"), end.iou)?;
                if let Some(v) = end.openness {
                    check_unit(&format!("{what} openness"), v)?;
                }
            }
        }
        for o in &self.objects {
            let boxes = [&o.goal, &o.start];
            for corner in boxes
                .iter()
                .flat_map(|b| b.corners.iter().chain([&b.center]))
            {
                check_point(&format!("object {}'s box", o.name), corner, c)?;
            }
            for v in [o.goal_openness, o.start_openness].into_iter().flatten() {
                check_unit(&format!("object {}'s openness", o.name), v)?;
            }
        }
        Ok(())
    }

    /// The page: the viewer script and this view's data, in one HTML file. The data is JSON
    /// inside a `<script type="application/json">` with `<`, `>` and `&` escaped, so no string
    /// from an input file can close the element; the script writes strings as text only.
    pub fn page(&self) -> Result<String> {
        self.validate().map_err(Error::InvalidConfig)?;
        let json = serde_json::to_string(self).expect("views serialise");
        let mut data = String::with_capacity(json.len() + 64);
        for ch in json.chars() {
            match ch {
                '<' => data.push_str("\\u003c"),
                '>' => data.push_str("\\u003e"),
                '&' => data.push_str("\\u0026"),
                '\u{2028}' => data.push_str("\\u2028"),
                '\u{2029}' => data.push_str("\\u2029"),
                c => data.push(c),
            }
        }
        let title = html_text(&self.title);
        let mut page = String::with_capacity(data.len() + SCRIPT.len() + TEMPLATE.len());
        // The template's three holes filled in order, so nothing inserted is searched again.
        let mut rest = TEMPLATE;
        for (marker, fill) in MARKERS.iter().zip([title.as_str(), data.as_str(), SCRIPT]) {
            let at = rest
                .find(marker)
                .expect("the template holds its markers in order");
            page.push_str(&rest[..at]);
            page.push_str(fill);
            rest = &rest[at + marker.len()..];
        }
        page.push_str(rest);
        Ok(page)
    }
}

const TEMPLATE: &str = include_str!("page.html");
const SCRIPT: &str = include_str!("viewer.js");
const MARKERS: [&str; 3] = ["<!--TITLE-->", "<!--DATA-->", "<!--SCRIPT-->"];

/// `text` safe as HTML text.
fn html_text(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for ch in text.chars() {
        match ch {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(at: [f64; 3]) -> BoxView {
        BoxView {
            center: at,
            corners: std::array::from_fn(|i| {
                std::array::from_fn(|a| at[a] + if i >> a & 1 == 1 { 0.05 } else { -0.05 })
            }),
        }
    }

    /// A small view: one component a side, one plan of one move, one object.
    fn small(name: &str) -> View {
        let component = |x: f64| ComponentView {
            mean: [x, 0.5, 0.0],
            covariance: [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]],
            rgb: [0.5; 3],
            weight: 1.0,
            points: 100,
            object: Some(name.into()),
        };
        let cloud = Cloud {
            xyz: vec![[0.0, 0.0, 0.0], [1.0, 2.0, -3.0]],
            rgb: vec![[255, 0, 0], [0, 255, 0]],
            ids: vec![0, 0],
            skipped: 0,
        };
        View {
            version: VIEW_VERSION,
            title: format!("episode {name}"),
            notes: vec![],
            centre: [0.0; 3],
            clouds: vec![cloud_view(name, &cloud, [0.0; 3], 10)],
            components: [vec![component(1.0)], vec![component(-1.0)]],
            plans: vec![PlanView {
                name: name.into(),
                moves: vec![MoveView {
                    from: [-1.0, 0.5, 0.0],
                    to: [1.0, 0.5, 0.0],
                    confidence: 0.9,
                    agreement: 1.0,
                    object: Some(name.into()),
                }],
                openness: vec![],
                pairs: vec![],
                metrics: None,
                objects: vec![ObjectEnd {
                    center: [1.0, 0.5, 0.0],
                    corners: cube([1.0, 0.5, 0.0]).corners,
                    openness: None,
                    status: Status::Fixed,
                    iou: 1.0,
                }],
            }],
            objects: vec![ObjectView {
                name: name.into(),
                category: name.into(),
                pickupable: true,
                moved: true,
                goal: cube([1.0, 0.5, 0.0]),
                start: cube([-1.0, 0.5, 0.0]),
                goal_openness: None,
                start_openness: None,
            }],
        }
    }

    /// The data element of a page, parsed back.
    fn data_of(page: &str) -> serde_json::Value {
        let open = r#"<script type="application/json" id="episode">"#;
        let start = page.find(open).unwrap() + open.len();
        let len = page[start..].find("</script>").unwrap();
        serde_json::from_str(&page[start..start + len]).unwrap()
    }

    /// A name from an input file cannot close the data element or the title: it arrives as
    /// the same string, and the page holds no tag it did not write.
    #[test]
    fn strings_from_files_cannot_inject_markup() {
        let evil = "</script><script>alert(1)</script><img src=x onerror=alert(2)>&\u{2028}";
        let page = small(evil).page().unwrap();
        assert!(!page.contains("<img"), "an injected tag reached the page");
        assert_eq!(
            page.matches("</script>").count(),
            2,
            "only the page's own scripts close"
        );
        let data = data_of(&page);
        assert_eq!(data["objects"][0]["name"], evil);
        assert_eq!(data["plans"][0]["moves"][0]["object"], evil);
        assert!(page.contains("<title>episode &lt;/script&gt;&lt;script&gt;"));
    }

    #[test]
    fn a_view_with_a_number_out_of_range_is_refused_with_what_is_wrong() {
        let mut v = small("cup");
        v.components[1][0].mean[2] = f64::NAN;
        let e = v.page().unwrap_err().to_string();
        assert!(e.contains("side 1's component 0's mean"), "{e}");
        let mut v = small("cup");
        v.plans[0].moves[0].to[0] = 1e300;
        let e = v.validate().unwrap_err();
        assert!(
            e.contains("cup: move 1's to") && e.contains("1000 m"),
            "{e}"
        );
        let mut v = small("cup");
        v.components[0][0].covariance[1][1] = -0.01;
        assert!(v
            .validate()
            .unwrap_err()
            .contains("not a finite positive definite"));
        let mut v = small("cup");
        v.plans[0].moves[0].confidence = 1.5;
        assert!(v.validate().unwrap_err().contains("confidence is 1.5"));
        let mut v = small("cup");
        v.plans[0].objects[0].corners[3] = [f64::INFINITY; 3];
        assert!(v.validate().unwrap_err().contains("cup's end box"));
    }

    /// Subsampling keeps one point per centimetre voxel, then every k-th up to the budget, the
    /// same points every time; positions come back within half a quantisation step.
    #[test]
    fn clouds_are_subsampled_to_the_budget_and_quantised_within_half_a_step() {
        let mut cloud = Cloud::default();
        for i in 0..5000u32 {
            let t = i as f32 * 0.7;
            // Every point twice: the second falls in the same voxel and is dropped.
            for _ in 0..2 {
                cloud
                    .xyz
                    .push([t.sin() * 4.0, (i % 97) as f32 * 0.03, t.cos() * 3.0]);
                cloud.rgb.push([(i % 256) as u8, 7, 9]);
                cloud.ids.push(0);
            }
        }
        let origin = [0.25, 0.0, -0.5];
        let v = cloud_view("c", &cloud, origin, 1000);
        // 5000 voxels kept, 1000 of them picked evenly.
        assert_eq!(v.points, 1000);
        assert_eq!(v.fused, 10_000);
        let again = cloud_view("c", &cloud, origin, 1000);
        assert_eq!(
            (v.xyz.as_str(), v.rgb.as_str()),
            (again.xyz.as_str(), again.rgb.as_str())
        );
        let b64 = base64::engine::general_purpose::STANDARD;
        let q = b64.decode(&v.xyz).unwrap();
        let rgb = b64.decode(&v.rgb).unwrap();
        assert_eq!((q.len(), rgb.len()), (6 * v.points, 3 * v.points));
        // The first kept point is the cloud's first: its position and colour come back.
        for a in 0..3 {
            let step = i16::from_le_bytes([q[2 * a], q[2 * a + 1]]) as f64;
            let back = origin[a] + v.scale * step;
            assert!((back - cloud.xyz[0][a] as f64).abs() <= 0.5 * v.scale + 1e-6);
        }
        assert_eq!(&rgb[..3], &cloud.rgb[0]);
        // Exactly the budget, odd or not; all the voxels when it is larger.
        assert_eq!(cloud_view("c", &cloud, origin, 7).points, 7);
        assert_eq!(cloud_view("c", &cloud, origin, 4999).points, 4999);
        assert_eq!(cloud_view("c", &cloud, origin, 1 << 20).points, 5000);
    }

    #[test]
    fn statuses_follow_the_energies_of_start_and_end() {
        assert_eq!(Status::of(0.7, 0.0), Status::Fixed);
        assert_eq!(Status::of(0.7, 0.2), Status::Misplaced);
        assert_eq!(Status::of(0.0, 0.2), Status::WronglyMoved);
        assert_eq!(Status::of(0.0, 0.0), Status::InPlace);
        let json = serde_json::to_string(&[Status::WronglyMoved, Status::InPlace]).unwrap();
        assert_eq!(json, r#"["wrongly moved","in place"]"#);
    }
}
