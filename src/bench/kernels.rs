//! `unshuffle bench kernels`: every tensor op of the denoiser at the shapes the model runs
//! (tokens 16 per scene, the `small` and `paper` widths, batches of scenes), with FLOPs and bytes
//! counted per call and the rate compared with the machine's measured limits.

use super::{machine, median, table};
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::error::Result;
use crate::ops::Activation;
use std::time::Instant;

/// Benchmark settings; the defaults are the shapes.
#[derive(Clone, Debug)]
pub struct Options {
    /// Scenes per batch; `None` picks 64, 1024, 4096 (64 only on the software adapter).
    pub batches: Option<Vec<usize>>,
    /// Tokens per scene.
    pub tokens: usize,
    /// Model widths and head counts: `small` (128, 4) and `paper` (512, 8).
    pub widths: Vec<(usize, usize)>,
    /// Keep repeating a case until this much time has been measured (at least 3 runs).
    pub min_seconds: f64,
    /// Skip cases whose FLOPs exceed this many seconds at the backend's expected rate.
    pub max_seconds_per_call: f64,
    /// Only ops whose name contains one of these (all when empty).
    pub ops: Vec<String>,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            batches: None,
            tokens: 16,
            widths: vec![(128, 4), (512, 8)],
            min_seconds: 0.5,
            max_seconds_per_call: 3.0,
            ops: Vec::new(),
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    pub op: String,
    pub d: usize,
    pub batch: usize,
    /// The op's operand shapes, e.g. `[16384,128]x[384,128]^T`.
    pub shape: String,
    pub runs: usize,
    pub median_ms: f64,
    pub gflops: f64,
    pub gbs: f64,
    /// GFLOP/s over the host's measured FMA peak (cpu and fallback run on the host's cores).
    pub peak_share: Option<f64>,
    /// `gpu-timestamps` (time between the pass's first and last timestamp) or `wall`.
    pub timing: &'static str,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub backend: String,
    pub device: String,
    pub host_peak_gflops: f64,
    /// The instruction set of the peak measurement (the widest the CPU has).
    pub host_peak_isa: &'static str,
    pub host_copy_gbs: f64,
    pub rows: Vec<Row>,
    pub skipped: Vec<String>,
}

/// Runs a case's op once on its device-resident inputs.
type RunOp = Box<dyn Fn(&Device) -> Result<Tensor>>;

/// One op at one shape: its inputs on the device, its cost, and how to run it.
struct Case {
    op: &'static str,
    shape: String,
    flops: f64,
    bytes: f64,
    run: RunOp,
}

fn random(n: usize, seed: u32) -> Vec<f32> {
    // A cheap deterministic fill in [-1, 1): benchmark inputs only need to be finite and varied.
    (0..n as u32)
        .map(|i| {
            let h = (i ^ seed)
                .wrapping_mul(0x9E37_79B9)
                .rotate_left(13)
                .wrapping_mul(0x85EB_CA6B);
            (h >> 8) as f32 / (1u32 << 23) as f32 - 1.0
        })
        .collect()
}

fn cases(dev: &Device, batch: usize, tokens: usize, d: usize, heads: usize) -> Result<Vec<Case>> {
    let rows = batch * tokens;
    let mut out = Vec::new();
    let x = dev.upload(&random(rows * d, 1), &[batch, tokens, d])?;
    for (name, n, k, act) in [
        ("linear qkv", 3 * d, d, Activation::None),
        ("linear ffn1+gelu", 4 * d, d, Activation::Gelu),
        ("linear ffn2", d, 4 * d, Activation::None),
    ] {
        let input = if k == d {
            x.clone()
        } else {
            dev.upload(&random(rows * k, 2), &[rows, k])?
        };
        let w = dev.upload(&random(n * k, 3), &[n, k])?;
        let b = dev.upload(&random(n, 4), &[n])?;
        out.push(Case {
            op: name,
            shape: format!("[{rows},{k}]x[{n},{k}]^T"),
            flops: 2.0 * (rows * n * k) as f64,
            bytes: 4.0 * (rows * k + n * k + n + rows * n) as f64,
            run: Box::new(move |dev| dev.linear(&input, &w, Some(&b), act)),
        });
    }
    let (g, b) = (
        dev.upload(&random(d, 5), &[d])?,
        dev.upload(&random(d, 6), &[d])?,
    );
    let xn = x.clone();
    out.push(Case {
        op: "layer_norm",
        shape: format!("[{rows},{d}]"),
        flops: 8.0 * (rows * d) as f64,
        bytes: 4.0 * (2 * rows * d + 2 * d) as f64,
        run: Box::new(move |dev| dev.layer_norm(&xn, &g, &b, 1e-5)),
    });
    let h = dev.upload(&random(rows * 4 * d, 7), &[rows, 4 * d])?;
    out.push(Case {
        op: "gelu",
        shape: format!("[{rows},{}]", 4 * d),
        flops: 20.0 * (rows * 4 * d) as f64,
        bytes: 8.0 * (rows * 4 * d) as f64,
        run: Box::new(move |dev| dev.gelu(&h)),
    });
    let (xa, xb) = (
        x.clone(),
        dev.upload(&random(rows * d, 8), &[batch, tokens, d])?,
    );
    out.push(Case {
        op: "add",
        shape: format!("[{rows},{d}]"),
        flops: (rows * d) as f64,
        bytes: 12.0 * (rows * d) as f64,
        run: Box::new(move |dev| dev.add(&xa, &xb)),
    });
    let qkv = dev.upload(&random(rows * 3 * d, 9), &[batch, tokens, 3 * d])?;
    // Ragged scenes: scene b has tokens - (b % 4) real tokens.
    let mask: Vec<u32> = (0..rows)
        .map(|i| ((i % tokens) < tokens - (i / tokens) % 4) as u32)
        .collect();
    let mask = dev.upload(&mask, &[batch, tokens])?;
    out.push(Case {
        op: "attention",
        shape: format!("[{batch},{tokens},{}] h={heads}", 3 * d),
        flops: 4.0 * (batch * tokens * tokens * d) as f64,
        bytes: 4.0 * (rows * 3 * d + rows + rows * d) as f64,
        run: Box::new(move |dev| dev.attention(&qkv, &mask, heads, None)),
    });
    let picked = rows / 2;
    let idx: Vec<u32> = (0..picked as u32).map(|i| 2 * i + 1).collect();
    let idx = dev.upload(&idx, &[picked])?;
    let src = x.reshape(&[rows, d]).expect("same length");
    out.push(Case {
        op: "gather_rows",
        shape: format!("[{rows},{d}] -> [{picked},{d}]"),
        flops: 0.0,
        bytes: 4.0 * (2 * picked * d + picked) as f64,
        run: Box::new(move |dev| dev.gather_rows(&src, &idx)),
    });
    Ok(out)
}

/// Times one call: GPU timestamps where the adapter has them, else wall-clock to completion.
fn time_once(dev: &Device, case: &Case) -> Result<(f64, &'static str)> {
    let t = Instant::now();
    let out = (case.run)(dev)?;
    let result = match dev.gpu() {
        Some(ctx) => match ctx.submit_timed() {
            Some(gpu_seconds) => (gpu_seconds, "gpu-timestamps"),
            None => (t.elapsed().as_secs_f64(), "wall"),
        },
        None => (t.elapsed().as_secs_f64(), "wall"),
    };
    drop(out);
    Ok(result)
}

/// Runs the benchmark, reporting progress on stderr.
pub fn run(dev: &Device, opts: &Options) -> Result<Report> {
    let software = dev.backend_name() == "fallback";
    eprintln!("measuring the host's peak f32 rate and copy bandwidth ...");
    let host_peak_gflops = machine::peak_gflops(1.0);
    let host_copy_gbs = machine::copy_bandwidth_gbs();
    // Expected rates for skipping cases: lavapipe runs WGSL at about 1 GFLOP/s here.
    let expected_gflops = match dev.backend_name() {
        "fallback" => 1.0,
        "cpu" => host_peak_gflops * 0.5,
        _ => f64::INFINITY,
    };
    let batches = opts.batches.clone().unwrap_or_else(|| {
        if software {
            vec![64]
        } else {
            vec![64, 1024, 4096]
        }
    });
    let mut rows = Vec::new();
    let mut skipped = Vec::new();
    for &(d, heads) in &opts.widths {
        for &batch in &batches {
            for case in cases(dev, batch, opts.tokens, d, heads)? {
                if !opts.ops.is_empty() && !opts.ops.iter().any(|o| case.op.contains(o.as_str())) {
                    continue;
                }
                let label = format!("{} d={d} batch={batch} {}", case.op, case.shape);
                let estimate = case.flops / (expected_gflops * 1e9);
                if estimate > opts.max_seconds_per_call {
                    skipped.push(format!(
                        "{label}: {:.1} GFLOP would take about {estimate:.0} s a call on {}",
                        case.flops / 1e9,
                        dev.backend_name()
                    ));
                    continue;
                }
                eprintln!("  {label}");
                time_once(dev, &case)?; // warm-up: pipelines, pool, caches
                let mut samples = Vec::new();
                let mut total = 0.0;
                let mut timing = "wall";
                while samples.len() < 3 || (total < opts.min_seconds && samples.len() < 200) {
                    let (s, how) = time_once(dev, &case)?;
                    samples.push(s);
                    total += s;
                    timing = how;
                }
                let runs = samples.len();
                let t = median(&mut samples);
                let gflops = case.flops / t / 1e9;
                rows.push(Row {
                    op: case.op.to_string(),
                    d,
                    batch,
                    shape: case.shape.clone(),
                    runs,
                    median_ms: t * 1e3,
                    gflops,
                    gbs: case.bytes / t / 1e9,
                    peak_share: (dev.backend_name() != "gpu" && case.flops > 0.0)
                        .then(|| gflops / host_peak_gflops),
                    timing,
                });
            }
        }
    }
    Ok(Report {
        backend: dev.backend_name().to_string(),
        device: dev.describe(),
        host_peak_gflops,
        host_peak_isa: machine::peak_isa(),
        host_copy_gbs,
        rows,
        skipped,
    })
}

impl Report {
    /// The table as Markdown-compatible text.
    pub fn to_table(&self) -> String {
        let header = [
            "op",
            "d",
            "batch",
            "shape",
            "median ms",
            "GFLOP/s",
            "GB/s",
            "% peak",
            "timing",
        ];
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| {
                vec![
                    r.op.clone(),
                    r.d.to_string(),
                    r.batch.to_string(),
                    r.shape.clone(),
                    format!("{:.3}", r.median_ms),
                    format!("{:.2}", r.gflops),
                    format!("{:.2}", r.gbs),
                    r.peak_share
                        .map_or("-".into(), |s| format!("{:.1}", 100.0 * s)),
                    r.timing.to_string(),
                ]
            })
            .collect();
        let mut out = format!(
            "backend: {}\nhost: peak f32 {:.1} GFLOP/s ({} FMA loop, all threads), copy {:.1} GB/s\n\n",
            self.device, self.host_peak_gflops, self.host_peak_isa, self.host_copy_gbs
        );
        out.push_str(&table(&header, &rows));
        for s in &self.skipped {
            out.push_str(&format!("\nskipped: {s}"));
        }
        out
    }
}
