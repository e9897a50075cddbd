//! The host memory a run may still take: checked before a large allocation, so that a command
//! asked for more than the machine has refuses with the figure instead of aborting in the
//! allocator.

use crate::error::{Error, Result};

/// Bytes this process can still allocate: the kernel's MemAvailable, and under a cgroup (v2)
/// limit what is left of it; `None` where neither can be read (not Linux), and no check is made.
pub fn available() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        t.lines()
            .find_map(|l| l.strip_prefix("MemAvailable:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            .map(|kb| kb * 1024)
    });
    let read = |name: &str| {
        std::fs::read_to_string(format!("/sys/fs/cgroup/{name}"))
            .ok()
            .and_then(|t| t.trim().parse::<u64>().ok())
    };
    // "max" (no limit) does not parse and leaves MemAvailable alone.
    let cgroup =
        read("memory.max").map(|max| max.saturating_sub(read("memory.current").unwrap_or(0)));
    match (meminfo, cgroup) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// Refuses `need` bytes for `what` when more than the machine has left (`available`).
pub fn check(need: u64, what: &str) -> Result<()> {
    match available() {
        Some(have) if need > have => Err(Error::InvalidConfig(format!(
            "{what} needs about {} of memory and this machine has {} available; ask for less",
            gib(need),
            gib(have)
        ))),
        _ => Ok(()),
    }
}

fn gib(bytes: u64) -> String {
    format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_need_beyond_the_machine_is_refused_with_both_figures() {
        if super::available().is_none() {
            eprintln!("no /proc/meminfo or cgroup: nothing to check");
            return;
        }
        let err = super::check(1 << 60, "this test").unwrap_err().to_string();
        assert!(
            err.contains("1073741824.0 GiB") && err.contains("available"),
            "{err}"
        );
        super::check(1 << 20, "this test").unwrap();
    }
}
