//! Splitting a tensor's rows into chunks that fit one storage binding at aligned offsets.

/// See [`super::GpuContext::row_chunks`].
pub fn row_chunks(
    rows: usize,
    row_bytes: &[u64],
    max_binding: u64,
    alignment: u64,
    max_rows: usize,
) -> Vec<std::ops::Range<usize>> {
    let widest = row_bytes.iter().copied().max().unwrap_or(4).max(1);
    // Rows per chunk must keep every binding's offset aligned: a multiple of
    // alignment / gcd(alignment, row_bytes) for each binding.
    let step = row_bytes
        .iter()
        .map(|&b| alignment / gcd(alignment, b.max(1)))
        .fold(1, lcm)
        .max(1);
    // Alignment is a hard requirement: a row wider than max_binding / step cannot be chunked
    // finer than `step` rows, and wgpu's validation reports the oversized binding.
    let fit = (max_binding / widest).min(max_rows as u64);
    let per_chunk = ((fit / step) * step).max(step) as usize;
    (0..rows)
        .step_by(per_chunk.max(1))
        .map(|r| r..(r + per_chunk).min(rows))
        .collect()
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

fn lcm(a: u64, b: u64) -> u64 {
    a / gcd(a, b) * b
}

#[cfg(test)]
mod tests {
    use super::row_chunks;

    #[test]
    fn chunks_cover_rows_and_respect_limits() {
        for rows in [0usize, 1, 7, 100, 1000] {
            for row_bytes in [[4u64, 12], [512, 2048], [36, 100]] {
                let chunks = row_chunks(rows, &row_bytes, 4096, 256, usize::MAX);
                let covered: usize = chunks.iter().map(|c| c.len()).sum();
                assert_eq!(covered, rows);
                for c in &chunks {
                    for &b in &row_bytes {
                        assert_eq!(c.start as u64 * b % 256, 0, "unaligned {c:?} {b}");
                        let step = 256 / super::gcd(256, b);
                        if step * b <= 4096 {
                            assert!(c.len() as u64 * b <= 4096, "{c:?} {b}");
                        }
                    }
                }
            }
        }
    }
}
