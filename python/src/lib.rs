//! The `unshuffle` Python module: the engine's plan, perceive, sample and merge on numpy arrays,
//! dicts and paths. Every call releases the GIL while the engine works; every engine error is
//! raised as `unshuffle.UnshuffleError` with the engine's message.

use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::{Path, PathBuf};
use unshuffle::bridge::SamplerConfig;
use unshuffle::episodes::condition::Condition;
use unshuffle::episodes::perceive::{perceive_set, select_episodes};
use unshuffle::io::npy::Array;
use unshuffle::io::{DirKind, Output, Shard};
use unshuffle::model::{sample_batch, Transformer, Weights};
use unshuffle::perception::pipeline::{Record, Scene, Settings};
use unshuffle::plan::recorded::{
    check_frames, check_openables, plan_recorded, read_intrinsics, read_openables, Additions,
    PlanFile,
};
use unshuffle::plan::{Confidence, PlanParams};
use unshuffle::scene::camera::{CameraPose, Intrinsics};
use unshuffle::scene::frames::StageFrames;
use unshuffle::scene::openable::Openable;
use unshuffle::tokens::TokenBatch;
use unshuffle::{BackendKind, Device};

pyo3::create_exception!(
    unshuffle,
    UnshuffleError,
    pyo3::exceptions::PyException,
    "An error of the unshuffle engine; its message names the file or argument and what is wrong."
);

fn err(e: impl std::fmt::Display) -> PyErr {
    UnshuffleError::new_err(e.to_string())
}

/// The device `backend` names; `None`: `$UNSHUFFLE_BACKEND`, else `auto` (as the command line).
fn device(backend: Option<&str>) -> unshuffle::Result<Device> {
    let kind = match backend {
        Some(b) => b.parse::<BackendKind>()?,
        None => std::env::var("UNSHUFFLE_BACKEND")
            .ok()
            .map_or(Ok(BackendKind::Auto), |b| b.parse())?,
    };
    Device::open(kind, None)
}

/// A path argument (str or os.PathLike), or `None` when `obj` is neither.
fn as_path(obj: &Bound<'_, PyAny>) -> Option<PathBuf> {
    obj.extract::<PathBuf>().ok()
}

/// `json.dumps(obj)` parsed into `T` (numpy scalars taken as numbers); `what` names the
/// argument in errors.
fn from_json<T: serde::de::DeserializeOwned>(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<T> {
    let py = obj.py();
    let kwargs = PyDict::new(py);
    let item = py
        .import("operator")?
        .getattr("methodcaller")?
        .call1(("item",))?;
    kwargs.set_item("default", item)?;
    let text: String = py
        .import("json")?
        .getattr("dumps")?
        .call((obj,), Some(&kwargs))
        .map_err(|e| err(format!("{what}: not JSON data ({e})")))?
        .extract()?;
    serde_json::from_str(&text).map_err(|e| err(format!("{what}: {e}")))
}

fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

/// A float array (any float dtype: float64 poses are common) as contiguous f32; integer
/// arrays are refused (a uint16 millimetre depth image is not metres).
fn f32_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Array<f32>> {
    let np = obj.py().import("numpy")?;
    let a = np
        .call_method1("asarray", (obj,))
        .map_err(|e| err(format!("{what}: not an array ({e})")))?;
    let kind: String = a.getattr("dtype")?.getattr("kind")?.extract()?;
    if kind != "f" {
        let dtype: String = a.getattr("dtype")?.str()?.extract()?;
        return Err(err(format!(
            "{what}: dtype {dtype}, expected a float array"
        )));
    }
    let a = np.call_method1("ascontiguousarray", (a, "float32"))?;
    let a: PyReadonlyArrayDyn<f32> = a.extract()?;
    Ok(Array {
        shape: a.shape().to_vec(),
        data: a.as_slice().map_err(err)?.to_vec(),
    })
}

/// A uint8 array (colours 0..255; a float image is refused rather than truncated).
fn u8_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Array<u8>> {
    let np = obj.py().import("numpy")?;
    let a = np.call_method1("asarray", (obj,))?;
    let dtype: String = a.getattr("dtype")?.str()?.extract()?;
    if dtype != "uint8" {
        return Err(err(format!(
            "{what}: dtype {dtype}, expected uint8 (0..255)"
        )));
    }
    let a: PyReadonlyArrayDyn<u8> = np.call_method1("ascontiguousarray", (a,))?.extract()?;
    Ok(Array {
        shape: a.shape().to_vec(),
        data: a.as_slice().map_err(err)?.to_vec(),
    })
}

/// One stage: a folder (`depth.npy`, `rgb.npy`, `poses.npy`) or a dict of arrays with keys
/// `depth` [F,H,W], `rgb` [F,H,W,3] uint8 and `poses` [F,4,4]; with the name of its depth
/// array for errors.
fn stage(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(StageFrames, PathBuf)> {
    if let Some(dir) = as_path(obj) {
        return Ok((
            StageFrames::read_recorded(&dir).map_err(err)?,
            dir.join("depth.npy"),
        ));
    }
    let d = obj.cast::<PyDict>().map_err(|_| {
        err(format!(
            "{what}: a stage folder or a dict of depth, rgb and poses"
        ))
    })?;
    let get = |key: &str| {
        d.get_item(key)?
            .ok_or_else(|| err(format!("{what}: no {key:?} array")))
    };
    let key = |k: &str| format!("{what}[{:?}]", k.trim_end_matches(".npy"));
    let depth = f32_array(&get("depth")?, &key("depth"))?;
    let rgb = u8_array(&get("rgb")?, &key("rgb"))?;
    let poses = f32_array(&get("poses")?, &key("poses"))?;
    let name = |file: &str| PathBuf::from(key(file));
    let frames = StageFrames::from_arrays(&name, depth, rgb, None, poses).map_err(err)?;
    Ok((frames, name("depth")))
}

fn shard_of(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Option<Shard>> {
    let Some(obj) = obj else { return Ok(None) };
    if let Ok(text) = obj.extract::<String>() {
        return text.parse().map(Some).map_err(err);
    }
    let (index, count): (usize, usize) = obj
        .extract()
        .map_err(|_| err("shard: \"I/N\" or a tuple (I, N)"))?;
    format!("{index}/{count}").parse().map(Some).map_err(err)
}

/// Plans one recorded scene: `walkthrough` and `unshuffle` are stage folders or dicts of
/// numpy arrays (`depth` [F,H,W] metres, `rgb` [F,H,W,3] uint8, `poses` [F,4,4] camera to
/// world in AI2-THOR's frame), `intrinsics` a dict (width, height, fx, fy, cx, cy) or a JSON
/// file, `weights` a safetensors file, `openables` (optional) the scene's openable parts as
/// episode.json's `room.openables` (a list or a JSON file); `register` refines the camera
/// poses, `photometric` corrects the unshuffle walk's exposure and white balance (as the
/// command line's flags). Returns plan.json's dict.
#[pyfunction]
#[pyo3(signature = (walkthrough, unshuffle, intrinsics, weights, *, openables=None,
    register=false, photometric=false, sample_steps=200, chains=16, seed=0, move_threshold=None,
    min_confidence=None, confidence="probability", backend=None))]
#[allow(clippy::too_many_arguments)]
fn plan<'py>(
    py: Python<'py>,
    walkthrough: &Bound<'py, PyAny>,
    unshuffle: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    weights: PathBuf,
    openables: Option<&Bound<'py, PyAny>>,
    register: bool,
    photometric: bool,
    sample_steps: usize,
    chains: usize,
    seed: u64,
    move_threshold: Option<f64>,
    min_confidence: Option<f64>,
    confidence: &str,
    backend: Option<&str>,
) -> PyResult<Bound<'py, PyAny>> {
    let (w, w_name) = stage(walkthrough, "walkthrough")?;
    let (u, u_name) = stage(unshuffle, "unshuffle")?;
    let k: Intrinsics = match as_path(intrinsics) {
        Some(p) => read_intrinsics(&p).map_err(err)?,
        None => from_json(intrinsics, "intrinsics")?,
    };
    let openables = openables_of(
        py,
        openables,
        c"unshuffle.plan: no openables, so an opened or closed drawer or door plans as a move",
    )?;
    let defaults = PlanParams::default();
    let params = PlanParams {
        move_threshold: move_threshold.unwrap_or(defaults.move_threshold),
        min_confidence: min_confidence.unwrap_or(defaults.min_confidence),
        confidence: match confidence {
            "probability" => Confidence::Probability,
            "agreement" => Confidence::Agreement,
            c => {
                return Err(err(format!(
                    "confidence {c:?}: \"probability\" or \"agreement\""
                )))
            }
        },
        ..defaults
    };
    let sampler = SamplerConfig {
        sample_steps,
        chains,
        seed,
        ..SamplerConfig::default()
    };
    let text = py
        .detach(|| -> unshuffle::Result<String> {
            check_frames([&w, &u], &k, [&w_name, &u_name])?;
            let weights = Weights::load(&weights)?;
            let dev = device(backend)?;
            let scene = Scene {
                id: "recording",
                intrinsics: &k,
                openables: openables.into(),
            };
            let p = plan_recorded(
                &dev,
                &weights,
                &scene,
                [&w, &u],
                Additions {
                    register,
                    photometric,
                },
                sampler,
                &params,
            )?;
            Ok(PlanFile::of(&p).to_json())
        })
        .map_err(err)?;
    json_to_py(py, &text)
}

/// `openables` as a path to a JSON list or the list itself; without them, `warning`.
fn openables_of(
    py: Python<'_>,
    openables: Option<&Bound<'_, PyAny>>,
    warning: &std::ffi::CStr,
) -> PyResult<Vec<Openable>> {
    Ok(match openables {
        None => {
            let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
            PyErr::warn(py, &category, warning, 1)?;
            Vec::new()
        }
        Some(o) => match as_path(o) {
            Some(p) => read_openables(&p).map_err(err)?,
            None => {
                let ops: Vec<Openable> = from_json(o, "openables")?;
                check_openables(&ops).map_err(err)?;
                ops
            }
        },
    })
}

/// Writes `unshuffle view`'s page of a recording and its plan to `out`: `walkthrough`,
/// `unshuffle`, `intrinsics` and `openables` as `plan` takes them, `plan` the dict `plan`
/// returned (or a plan.json path). Perception runs with the settings of `weights` (the
/// weights the plan came from; the defaults without them) to draw the clouds and the
/// components; `points` bounds the clouds. Returns the page's size in bytes.
#[pyfunction]
#[pyo3(signature = (walkthrough, unshuffle, intrinsics, plan, out, *, openables=None,
    weights=None, points=unshuffle::view::DEFAULT_POINTS, backend=None))]
#[allow(clippy::too_many_arguments)]
fn view(
    py: Python<'_>,
    walkthrough: &Bound<'_, PyAny>,
    unshuffle: &Bound<'_, PyAny>,
    intrinsics: &Bound<'_, PyAny>,
    plan: &Bound<'_, PyAny>,
    out: PathBuf,
    openables: Option<&Bound<'_, PyAny>>,
    weights: Option<PathBuf>,
    points: usize,
    backend: Option<&str>,
) -> PyResult<usize> {
    use unshuffle::view::build::{record_of, recording, RecordedPlan, ViewSettings};
    let (w, w_name) = stage(walkthrough, "walkthrough")?;
    let (u, u_name) = stage(unshuffle, "unshuffle")?;
    let k: Intrinsics = match as_path(intrinsics) {
        Some(p) => read_intrinsics(&p).map_err(err)?,
        None => from_json(intrinsics, "intrinsics")?,
    };
    let warning =
        c"unshuffle.view: no openables, so an opened or closed drawer or door is drawn as components";
    let openables = openables_of(py, openables, warning)?;
    let (file, plan_name) = match as_path(plan) {
        Some(p) => (PlanFile::read(&p).map_err(err)?, p),
        None => {
            let file: PlanFile = from_json(plan, "plan")?;
            let version = unshuffle::plan::recorded::PLAN_VERSION;
            if file.version != version {
                return Err(err(format!(
                    "plan: version {}; this build reads version {version}",
                    file.version
                )));
            }
            (file, PathBuf::from("plan"))
        }
    };
    py.detach(|| -> unshuffle::Result<usize> {
        check_frames([&w, &u], &k, [&w_name, &u_name])?;
        let output = Output::file(&out, &[])?;
        let weights = weights
            .map(|p| Weights::load(&p).map(|w| (p, w)))
            .transpose()?;
        let named = weights
            .as_ref()
            .map(|(p, w)| (p.to_str().unwrap_or("weights"), w));
        let record = record_of(named)?;
        let dev = device(backend)?;
        let scene = Scene {
            id: "recording",
            intrinsics: &k,
            openables: openables.into(),
        };
        let settings = ViewSettings {
            points,
            sampler: SamplerConfig::default(),
            plan: PlanParams::default(),
        };
        let planned = RecordedPlan::File(&plan_name, &file);
        let page = recording(&dev, &scene, [&w, &u], &record, planned, &settings)?.page()?;
        output.write(page.as_bytes())?;
        Ok(page.len())
    })
    .map_err(err)
}

/// Perceives the episodes in `episodes` (a directory of episode directories; the first
/// `limit`, then shard `shard`, "I/N" or (I, N)) with the default settings and writes the
/// token data set to `out`, whole. Returns the perception's quality summary as a dict.
#[pyfunction]
#[pyo3(signature = (episodes, out, *, limit=None, shard=None, batch=64, backend=None))]
fn perceive<'py>(
    py: Python<'py>,
    episodes: PathBuf,
    out: PathBuf,
    limit: Option<usize>,
    shard: Option<&Bound<'py, PyAny>>,
    batch: usize,
    backend: Option<&str>,
) -> PyResult<Bound<'py, PyAny>> {
    let shard = shard_of(shard)?;
    let text = py
        .detach(|| -> unshuffle::Result<String> {
            let out = Output::dir(&out, DirKind::Tokens, &[episodes.as_path()], false)?;
            let selection = select_episodes(&episodes, limit, shard)?;
            let record = Record {
                settings: Settings::default(),
                depth_noise: 0.0,
            };
            let dev = device(backend)?;
            let (set, quality) = perceive_set(
                &dev,
                &selection,
                &record,
                &Condition::default(),
                batch,
                &mut || {},
            )?;
            set.write_to(&out)?;
            Ok(serde_json::to_string(&quality).expect("quality serialises"))
        })
        .map_err(err)?;
    json_to_py(py, &text)
}

/// Merges token sets of shards (`perceive(..., shard=...)`, in any order) into `out`: the
/// set one unsharded `perceive` writes, byte for byte.
#[pyfunction]
fn merge(py: Python<'_>, token_sets: Vec<PathBuf>, out: PathBuf) -> PyResult<()> {
    py.detach(|| -> unshuffle::Result<()> {
        let inputs: Vec<&Path> = token_sets.iter().map(PathBuf::as_path).collect();
        let out = Output::dir(&out, DirKind::Tokens, &inputs, false)?;
        unshuffle::tokens::merge::merge_dirs(&token_sets)?.write_to(&out)
    })
    .map_err(err)
}

/// The bridge sampler on a token batch directory: a dict of numpy arrays `x0` [B,C,Nq,10],
/// `x0_mean` [B,Nq,10], `spread` [B,Nq] (metres) and, with the pointer decoder, `assign`
/// [B,Nq,Nc+1].
#[pyfunction]
#[pyo3(signature = (weights, batch, *, sample_steps=200, chains=16, seed=0, eta=1.0, backend=None))]
#[allow(clippy::too_many_arguments)]
fn sample<'py>(
    py: Python<'py>,
    weights: PathBuf,
    batch: PathBuf,
    sample_steps: usize,
    chains: usize,
    seed: u64,
    eta: f64,
    backend: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let config = SamplerConfig {
        sample_steps,
        eta,
        chains,
        seed,
    };
    let (tokens, out) = py
        .detach(|| -> unshuffle::Result<_> {
            let w = Weights::load(&weights)?;
            let tokens = TokenBatch::read(&batch)?;
            let dev = device(backend)?;
            let model = Transformer::new(&dev, &w)?;
            let out = sample_batch(&dev, &model, &tokens, config, 0, &mut |_| {})?;
            Ok((tokens, out))
        })
        .map_err(err)?;
    let (b, c, nq, nc) = (
        tokens.episodes,
        chains,
        tokens.query_tokens,
        tokens.context_tokens,
    );
    let d = PyDict::new(py);
    let put = |name: &str, data: Vec<f32>, shape: &[usize]| -> PyResult<()> {
        let a: Bound<'py, PyArrayDyn<f32>> = data.into_pyarray(py).reshape(shape.to_vec())?;
        d.set_item(name, a)
    };
    put("x0", out.x0, &[b, c, nq, 10])?;
    put("x0_mean", out.mean, &[b, nq, 10])?;
    put("spread", out.spread, &[b, nq])?;
    if let Some(p) = out.assignment {
        put("assign", p, &[b, nq, nc + 1])?;
    }
    Ok(d)
}

/// AI2-THOR's camera pose as a 4x4 camera-to-world matrix (float32): `position` is the
/// event's `metadata["cameraPosition"]` (x, y, z), `rotation_y` the agent's `rotation["y"]`,
/// `horizon` its `cameraHorizon` (degrees, positive looks down).
#[pyfunction]
fn thor_pose<'py>(
    py: Python<'py>,
    position: (f64, f64, f64),
    rotation_y: f64,
    horizon: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let m =
        CameraPose::from_thor([position.0, position.1, position.2], rotation_y, horizon).matrix();
    let flat: Vec<f32> = m.iter().flatten().copied().collect();
    Ok(flat.into_pyarray(py).reshape(vec![4, 4])?.into_any())
}

/// AI2-THOR's intrinsics for frames of `width` x `height` at `field_of_view` (its
/// `fieldOfView`: Unity's vertical field of view, degrees), as plan's intrinsics dict.
#[pyfunction]
fn thor_intrinsics<'py>(
    py: Python<'py>,
    width: u32,
    height: u32,
    field_of_view: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let k = Intrinsics::from_thor(width, height, field_of_view);
    k.validate().map_err(err)?;
    json_to_py(
        py,
        &serde_json::to_string(&k).expect("intrinsics serialise"),
    )
}

#[pymodule]
#[pyo3(name = "unshuffle")]
fn python_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("UnshuffleError", m.py().get_type::<UnshuffleError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(plan, m)?)?;
    m.add_function(wrap_pyfunction!(view, m)?)?;
    m.add_function(wrap_pyfunction!(perceive, m)?)?;
    m.add_function(wrap_pyfunction!(merge, m)?)?;
    m.add_function(wrap_pyfunction!(sample, m)?)?;
    m.add_function(wrap_pyfunction!(thor_pose, m)?)?;
    m.add_function(wrap_pyfunction!(thor_intrinsics, m)?)?;
    Ok(())
}
