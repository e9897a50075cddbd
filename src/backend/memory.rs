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
    match (meminfo, cgroup_left()) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// What is left under this process's own cgroup limit: the limit less what the group uses,
/// its reclaimable page cache (inactive files) not counted; `None` without a limit. Version 2
/// (`0::PATH`: memory.max) or version 1 (`N:memory:PATH`: memory.limit_in_bytes), the group's
/// own directory or, in a container that mounts its group as the root, the root's.
fn cgroup_left() -> Option<u64> {
    let own = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let read = |path: String| std::fs::read_to_string(path).ok();
    let number = |text: Option<String>| text?.trim().parse::<u64>().ok();
    let stat = |text: Option<String>, key: &str| {
        text?.lines().find_map(|l| {
            l.strip_prefix(key)
                .and_then(|v| v.strip_prefix(' '))
                .and_then(|v| v.trim().parse::<u64>().ok())
        })
    };
    for line in own.lines() {
        let mut parts = line.splitn(3, ':');
        let (_, controllers, rel) = (parts.next()?, parts.next()?, parts.next()?);
        let rel = rel.trim().trim_end_matches('/');
        let (root, max, used, inactive) = match controllers {
            "" => (
                "/sys/fs/cgroup",
                "memory.max",
                "memory.current",
                "inactive_file",
            ),
            c if c.split(',').any(|c| c == "memory") => (
                "/sys/fs/cgroup/memory",
                "memory.limit_in_bytes",
                "memory.usage_in_bytes",
                "total_inactive_file",
            ),
            _ => continue,
        };
        for dir in [format!("{root}{rel}"), root.to_string()] {
            // "max" (v2's no limit) does not parse; v1 says no limit with a huge number.
            let Some(limit) = number(read(format!("{dir}/{max}"))) else {
                continue;
            };
            let Some(current) = number(read(format!("{dir}/{used}"))) else {
                continue;
            };
            if limit >= 1 << 60 {
                return None;
            }
            let cache = stat(read(format!("{dir}/memory.stat")), inactive).unwrap_or(0);
            return Some(limit.saturating_sub(current.saturating_sub(cache)));
        }
    }
    None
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
