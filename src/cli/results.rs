//! What `eval` prints and dumps, and `unshuffle merge`: the tables of a run split over
//! episode ranges (`eval --skip/--limit --dump`, one dump a shard) made from the dumps.

use super::{CliResult, Replace};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use unshuffle::bench::table;
use unshuffle::episodes::condition::Condition;
use unshuffle::eval::metrics::{
    paired, EpisodeMetrics, Estimate, FailureRates, Summary, FAILURE_KINDS,
};
use unshuffle::eval::run::MethodResult;
use unshuffle::io::shard::check_shards;
use unshuffle::io::{DirKind, Output, ShardOf};
use unshuffle::Error;

/// One row of a table: a method's metrics per episode (in episode order) and its speed.
pub struct Row {
    pub method: String,
    pub summary: Summary,
    pub episodes_per_s: f64,
    pub latency_ms: f64,
    /// (episode id, metrics), sorted by id.
    pub episodes: Vec<(String, EpisodeMetrics)>,
}

impl From<&MethodResult> for Row {
    fn from(r: &MethodResult) -> Self {
        Self {
            method: r.method.clone(),
            summary: r.summary,
            episodes_per_s: r.episodes_per_s,
            latency_ms: r.latency_ms,
            episodes: r
                .episodes
                .iter()
                .map(|e| (e.id.clone(), e.metrics))
                .collect(),
        }
    }
}

/// Every row's metrics with their 95% intervals, and its speed.
pub fn metrics_table(rows: &[Row]) -> String {
    let ci = |e: &Estimate, pct: f64| {
        format!("{:.1} [{:.1}, {:.1}]", pct * e.mean, pct * e.lo, pct * e.hi)
    };
    let ci3 = |e: &Estimate| format!("{:.3} [{:.3}, {:.3}]", e.mean, e.lo, e.hi);
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.method.clone(),
                ci(&r.summary.success, 100.0),
                ci(&r.summary.fixed_strict, 100.0),
                ci3(&r.summary.misplaced),
                ci3(&r.summary.energy),
                format!("{:.2}", r.episodes_per_s),
                format!("{:.0}", r.latency_ms),
            ]
        })
        .collect();
    let header = [
        "method",
        "Success %",
        "Fixed Strict %",
        "Misplaced",
        "Energy",
        "episodes/s",
        "latency ms",
    ];
    table(&header, &cells)
}

/// Every row's failures per 100 episodes by kind (`Failures`), when every row has them.
pub fn failures_table(rows: &[Row]) -> Option<String> {
    let rates: Vec<FailureRates> = rows
        .iter()
        .map(|r| r.summary.failures)
        .collect::<Option<_>>()?;
    let cells: Vec<Vec<String>> = rows
        .iter()
        .zip(&rates)
        .map(|(r, f)| {
            let mut line = vec![r.method.clone(), format!("{:.1}", f.failed_episodes)];
            line.extend(f.kinds().iter().map(|v| format!("{v:.1}")));
            line
        })
        .collect();
    let mut header = vec!["method", "episodes failed"];
    header.extend(FAILURE_KINDS);
    Some(format!(
        "failures per 100 episodes (objects of each kind):\n{}",
        table(&header, &cells)
    ))
}

/// The first row minus each other row on the same episodes (paired bootstrap intervals).
pub fn paired_table(rows: &[Row]) -> Option<String> {
    let (first, others) = rows.split_first().filter(|(_, o)| !o.is_empty())?;
    let metrics = |r: &Row| -> Vec<_> { r.episodes.iter().map(|e| e.1).collect() };
    let ci_pts = |e: &Estimate| {
        format!(
            "{:+.1} [{:+.1}, {:+.1}]",
            100.0 * e.mean,
            100.0 * e.lo,
            100.0 * e.hi
        )
    };
    let cells: Vec<Vec<String>> = others
        .iter()
        .map(|r| {
            let [s, f] = paired(&metrics(first), &metrics(r));
            vec![r.method.clone(), ci_pts(&s), ci_pts(&f)]
        })
        .collect();
    Some(format!(
        "paired differences, {} minus each row, points (same episodes):\n{}",
        first.method,
        table(&["method", "Success", "Fixed Strict"], &cells)
    ))
}

/// One line per condition, one column per method: Success % (Fixed Strict %); then what each
/// condition costs each method against the first condition (paired, same episodes).
pub fn condition_table(conditions: &[Condition], rows: &[Vec<MethodResult>]) -> String {
    let strip = |c: &Condition, m: &str| m.strip_prefix(&format!("{c}: ")).unwrap_or(m).to_string();
    let methods: Vec<String> = rows[0]
        .iter()
        .map(|r| strip(&conditions[0], &r.method))
        .collect();
    let metrics = |r: &MethodResult| -> Vec<EpisodeMetrics> {
        r.episodes.iter().map(|e| e.metrics).collect()
    };
    let header: Vec<&str> = std::iter::once("condition")
        .chain(methods.iter().map(String::as_str))
        .collect();
    let level = conditions
        .iter()
        .zip(rows)
        .map(|(c, these)| {
            std::iter::once(c.to_string())
                .chain(these.iter().map(|r| {
                    format!(
                        "{:.1} ({:.1})",
                        100.0 * r.summary.success.mean,
                        100.0 * r.summary.fixed_strict.mean
                    )
                }))
                .collect()
        })
        .collect::<Vec<Vec<String>>>();
    let cost = conditions
        .iter()
        .zip(rows)
        .skip(1)
        .map(|(c, these)| {
            std::iter::once(c.to_string())
                .chain(these.iter().zip(&rows[0]).map(|(r, base)| {
                    let [s, _] = paired(&metrics(r), &metrics(base));
                    format!(
                        "{:+.1} [{:+.1}, {:+.1}]",
                        100.0 * s.mean,
                        100.0 * s.lo,
                        100.0 * s.hi
                    )
                }))
                .collect()
        })
        .collect::<Vec<Vec<String>>>();
    format!(
        "Success % (Fixed Strict %) by condition:\n{}\nSuccess points against {} (paired):\n{}",
        table(&header, &level),
        conditions[0],
        table(&header, &cost)
    )
}

/// `rows.json` of a dump: the run's settings (`eval`'s record: what must agree between shards of
/// one run), then the rows in table order, where their episodes are, their speed.
#[derive(Serialize, Deserialize)]
struct DumpRecord {
    run: serde_json::Map<String, serde_json::Value>,
    /// Which shard of the run (`eval --shard`); absent for a whole run or `--skip/--limit`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    shard: Option<ShardOf>,
    rows: Vec<RowRecord>,
}

#[derive(Serialize, Deserialize)]
struct RowRecord {
    method: String,
    dir: String,
    episodes: usize,
    latency_ms: f64,
}

const ROWS_FILE: &str = "rows.json";

/// Writes the dump `out` whole: `rows.json` (with `run`, the run's settings) and one JSON per
/// episode and method (`METHOD/ID.json`).
pub fn write_dump(
    out: &Output,
    run: serde_json::Map<String, serde_json::Value>,
    shard: Option<ShardOf>,
    rows: &[MethodResult],
) -> CliResult {
    let slug = |m: &str| m.replace([' ', '(', ')', '+', ',', '>', '=', '/', ':'], "_");
    let records: Vec<RowRecord> = rows
        .iter()
        .map(|r| RowRecord {
            method: r.method.clone(),
            dir: slug(&r.method),
            episodes: r.episodes.len(),
            latency_ms: r.latency_ms,
        })
        .collect();
    out.write_dir(|tmp| {
        for (r, rec) in rows.iter().zip(&records) {
            let mut ids = std::collections::BTreeSet::new();
            for e in &r.episodes {
                // Two episodes of one id would share a file; shards are told apart by ids.
                if !ids.insert(e.id.as_str()) {
                    return Err(Error::InvalidConfig(format!(
                        "two episodes have the id {}: a dump keeps one file per id",
                        e.id
                    )));
                }
                let text = serde_json::to_string_pretty(e).expect("episode results serialise");
                let file = tmp.join(&rec.dir).join(format!("{}.json", e.id));
                unshuffle::io::write_atomic(&file, text.as_bytes())?;
            }
        }
        let dump = DumpRecord {
            run,
            shard,
            rows: records,
        };
        let text = serde_json::to_string_pretty(&dump).expect("rows serialise");
        unshuffle::io::write_atomic(&tmp.join(ROWS_FILE), text.as_bytes())
    })?;
    Ok(())
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> unshuffle::Result<T> {
    let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
    serde_json::from_str(&text).map_err(|e| Error::Format {
        path: path.to_path_buf(),
        msg: format!("invalid: {e}"),
    })
}

/// The rows of several dumps (shards of one run over disjoint episodes) as one table's: the
/// same rows in every dump, no episode twice, every row on the same episodes.
pub fn merge_dumps(dumps: &[PathBuf]) -> unshuffle::Result<Vec<Row>> {
    #[derive(Deserialize)]
    struct Dumped {
        id: String,
        metrics: EpisodeMetrics,
    }
    let bad = |path: &Path, msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let mut order: Option<Vec<String>> = None;
    let mut first_run: Option<(PathBuf, serde_json::Map<String, serde_json::Value>)> = None;
    let mut rows: BTreeMap<String, (Vec<(String, EpisodeMetrics)>, f64)> = BTreeMap::new();
    let mut seen: BTreeMap<(String, String), PathBuf> = BTreeMap::new();
    let mut shards = Vec::new();
    for dump in dumps {
        let rows_file = dump.join(ROWS_FILE);
        let text = std::fs::read_to_string(&rows_file).map_err(Error::io(&rows_file))?;
        if text.trim_start().starts_with('[') {
            return Err(bad(
                &rows_file,
                "a dump made before dumps recorded their run's settings, which merge compares; \
                 evaluate that shard again"
                    .into(),
            ));
        }
        let DumpRecord {
            run,
            shard,
            rows: records,
        } = serde_json::from_str(&text).map_err(|e| bad(&rows_file, format!("invalid: {e}")))?;
        shards.push((rows_file.clone(), shard));
        match &first_run {
            None => first_run = Some((rows_file.clone(), run)),
            Some((first_file, first)) => {
                let keys: std::collections::BTreeSet<&String> =
                    first.keys().chain(run.keys()).collect();
                let null = serde_json::Value::Null;
                if let Some(k) = keys
                    .into_iter()
                    .find(|k| first.get(*k).unwrap_or(&null) != run.get(*k).unwrap_or(&null))
                {
                    let show = |m: &serde_json::Map<String, serde_json::Value>| {
                        m.get(k).map_or("absent".into(), |v| v.to_string())
                    };
                    return Err(bad(
                        &rows_file,
                        format!(
                            "`{k}` is {} here but {} in {}: shards of different runs do not merge",
                            show(&run),
                            show(first),
                            first_file.display()
                        ),
                    ));
                }
            }
        }
        let methods: Vec<String> = records.iter().map(|r| r.method.clone()).collect();
        match &order {
            None => order = Some(methods),
            Some(o) if *o != methods => {
                return Err(bad(
                    &dump.join(ROWS_FILE),
                    format!("rows {methods:?}, but the first dump has {o:?}"),
                ))
            }
            Some(_) => {}
        }
        for rec in &records {
            let dir = dump.join(&rec.dir);
            let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
                .map_err(Error::io(&dir))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "json"))
                .collect();
            files.sort();
            if files.len() != rec.episodes {
                return Err(bad(
                    &dir,
                    format!(
                        "{} episode files, rows.json says {}",
                        files.len(),
                        rec.episodes
                    ),
                ));
            }
            let row = rows.entry(rec.method.clone()).or_default();
            row.1 += rec.latency_ms * rec.episodes as f64;
            for f in files {
                let d: Dumped = read_json(&f)?;
                if let Some(first) = seen.insert((rec.method.clone(), d.id.clone()), f.clone()) {
                    return Err(bad(
                        &f,
                        format!(
                            "episode {} is also in {}: shards must not overlap",
                            d.id,
                            first.display()
                        ),
                    ));
                }
                row.0.push((d.id, d.metrics));
            }
        }
    }
    check_shards(&shards)?;
    let order = order.ok_or_else(|| Error::InvalidConfig("no dumps to merge".into()))?;
    let mut out: Vec<Row> = Vec::new();
    for method in order {
        let (mut episodes, latency_sum) = rows.remove(&method).unwrap_or_default();
        episodes.sort_by(|a, b| a.0.cmp(&b.0));
        if let Some(first) = out.first() {
            let ids =
                |r: &[(String, EpisodeMetrics)]| r.iter().map(|e| e.0.clone()).collect::<Vec<_>>();
            if ids(&first.episodes) != ids(&episodes) {
                return Err(Error::InvalidConfig(format!(
                    "rows `{}` and `{method}` are not on the same episodes",
                    first.method
                )));
            }
        }
        let n = episodes.len().max(1) as f64;
        let metrics: Vec<EpisodeMetrics> = episodes.iter().map(|e| e.1).collect();
        out.push(Row {
            summary: Summary::of(&metrics),
            episodes_per_s: 1e3 * n / latency_sum.max(f64::MIN_POSITIVE),
            latency_ms: latency_sum / n,
            method,
            episodes,
        });
    }
    Ok(out)
}

#[derive(clap::Args)]
pub struct MergeArgs {
    /// The shards' outputs, in any order: eval dumps (`eval --dump`), or token sets
    /// (`perceive --shard I/N`).
    #[arg(required = true)]
    dumps: Vec<PathBuf>,
    /// Token sets: the merged set's directory.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    replace: Replace,
    #[arg(long)]
    json: bool,
}

/// `unshuffle merge`: token sets into one set, or the table of the dumps' episodes together.
pub fn merge(a: MergeArgs) -> CliResult {
    // Every input of one kind: token sets (meta.json) or eval dumps (rows.json).
    let kind = |d: &Path| {
        if d.join("meta.json").is_file() {
            Ok(true)
        } else if d.join(ROWS_FILE).is_file() {
            Ok(false)
        } else {
            Err(format!(
                "{}: neither a token set (meta.json) nor an eval dump ({ROWS_FILE})",
                d.display()
            ))
        }
    };
    let sets = kind(&a.dumps[0])?;
    for d in &a.dumps[1..] {
        if kind(d)? != sets {
            return Err(format!(
                "{} and {}: token sets and eval dumps do not merge together",
                a.dumps[0].display(),
                d.display()
            )
            .into());
        }
    }
    if sets {
        let Some(out) = &a.out else {
            return Err("merging token sets needs --out DIR".into());
        };
        let inputs: Vec<&Path> = a.dumps.iter().map(PathBuf::as_path).collect();
        let out_dir = Output::dir(out, DirKind::Tokens, &inputs, a.replace.force)?;
        let set = unshuffle::tokens::merge::merge_dirs(&a.dumps)?;
        set.write_to(&out_dir)?;
        eprintln!(
            "{} episodes from {} token sets; wrote {}",
            set.batch.episodes,
            a.dumps.len(),
            out.display()
        );
        return Ok(());
    }
    if a.out.is_some() {
        return Err("--out is for token sets; dumps merge into a table".into());
    }
    let rows = merge_dumps(&a.dumps)?;
    if a.json {
        let out: Vec<_> = rows
            .iter()
            .map(|r| serde_json::json!({ "method": r.method, "summary": r.summary, "episodes": r.episodes.len() }))
            .collect();
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let n = rows.first().map_or(0, |r| r.episodes.len());
    // Shards left out are no error (a partial table can be wanted), but are said.
    let in_set = read_json::<serde_json::Value>(&a.dumps[0].join(ROWS_FILE))
        .ok()
        .and_then(|v| v["run"]["episodes_in_set"].as_u64());
    if let Some(m) = in_set.filter(|&m| m != n as u64) {
        eprintln!("note: these dumps hold {n} of the {m} episodes of their run's set; the table is of those alone");
    }
    println!("{n} episodes from {} dumps", a.dumps.len());
    println!("{}", metrics_table(&rows));
    if let Some(failures) = failures_table(&rows) {
        println!("\n{failures}");
    }
    if let Some(diffs) = paired_table(&rows) {
        println!("\n{diffs}");
    }
    Ok(())
}
