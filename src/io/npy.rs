//! `.npy` arrays (numpy's format, little-endian, C order) through the npyz crate, with the
//! checks the pipeline needs: dtype and rank, and errors that name the file.

use super::write_atomic;
use crate::error::{Error, Result};
use npyz::WriterBuilder;
use std::path::Path;

/// An array read from disk: its shape and elements.
#[derive(Clone, Debug, PartialEq)]
pub struct Array<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

fn format(path: &Path, msg: impl Into<String>) -> Error {
    Error::Format {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// Reads an array of element type `T` (`f32`, `u32`, `i32`, `u8`) and rank `rank`.
pub fn read<T>(path: &Path, rank: usize) -> Result<Array<T>>
where
    T: npyz::Deserialize + npyz::AutoSerialize + bytemuck::Pod,
{
    let bytes = std::fs::read(path).map_err(Error::io(path))?;
    // npyz multiplies the header's shape out without a check: refuse a shape the bytes
    // cannot hold before it sees the file.
    if let Some(shape) = header_shape(&bytes) {
        let need = shape
            .iter()
            .try_fold(std::mem::size_of::<T>() as u64, |n, &d| n.checked_mul(d));
        if need.is_none_or(|need| need > bytes.len() as u64) {
            return Err(format(
                path,
                format!(
                    "shape {shape:?} needs more than the file's {} bytes",
                    bytes.len()
                ),
            ));
        }
    }
    // The header, parsed once; `rest` is what follows it (the elements).
    let mut rest = &bytes[..];
    let header = npyz::NpyHeader::from_reader(&mut rest)
        .map_err(|e| format(path, format!("not a valid .npy file: {e}")))?;
    let file = npyz::NpyFile::with_header(header, rest);
    let shape: Vec<usize> = file
        .shape()
        .iter()
        .map(|&d| usize::try_from(d))
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| {
            format(
                path,
                format!("shape {:?} does not fit memory", file.shape()),
            )
        })?;
    // The header's shape is checked against the bytes present before anything is allocated
    // (npyz would multiply it out with wrapping arithmetic).
    let elements = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    let size = std::mem::size_of::<T>();
    match elements.and_then(|n| n.checked_mul(size)) {
        Some(need) if need <= bytes.len() => {}
        _ => {
            return Err(format(
                path,
                format!(
                    "shape {shape:?} needs more than the file's {} bytes",
                    bytes.len()
                ),
            ))
        }
    }
    if shape.len() != rank {
        return Err(format(
            path,
            format!("expected {rank} dimensions, found shape {shape:?}"),
        ));
    }
    if file.order() != npyz::Order::C {
        return Err(format(
            path,
            "Fortran-ordered arrays are not supported; save with C order",
        ));
    }
    let want = T::default_dtype();
    if file.dtype() != want {
        return Err(format(
            path,
            format!(
                "expected dtype {}, found {}",
                want.descr(),
                file.dtype().descr()
            ),
        ));
    }
    let data = if cfg!(target_endian = "little") {
        // The dtype is T's own little-endian one (checked above): the elements are the bytes
        // after the header as they lie, copied at once (npyz decodes them one by one).
        let need = elements.unwrap_or(0) * size;
        if rest.len() < need {
            return Err(format(
                path,
                format!("cannot read the elements: {} bytes for {need}", rest.len()),
            ));
        }
        bytemuck::pod_collect_to_vec(&rest[..need])
    } else {
        file.into_vec::<T>()
            .map_err(|e| format(path, format!("cannot read the elements: {e}")))?
    };
    if Some(data.len()) != elements {
        return Err(format(
            path,
            format!("{} elements for shape {shape:?}", data.len()),
        ));
    }
    Ok(Array { shape, data })
}

/// The `'shape': (..)` of a `.npy` header, if the header has one that parses (a malformed
/// header is left to npyz to describe).
fn header_shape(bytes: &[u8]) -> Option<Vec<u64>> {
    let text = &bytes[..bytes.len().min(4096)];
    let text = String::from_utf8_lossy(text);
    let start = text.find("'shape'")?;
    let open = start + text[start..].find('(')?;
    let close = open + text[open..].find(')')?;
    text[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.trim_end_matches('L').parse::<u64>().ok())
        .collect()
}

/// Reads an f32 array and rejects NaN or infinite elements (they would travel on silently).
pub fn read_f32(path: &Path, rank: usize) -> Result<Array<f32>> {
    let a = read::<f32>(path, rank)?;
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        return Err(format(
            path,
            format!("element {i} is {} (not finite)", a.data[i]),
        ));
    }
    Ok(a)
}

/// Writes an array atomically.
pub fn write<T>(path: &Path, shape: &[usize], data: &[T]) -> Result<()>
where
    T: npyz::Serialize + npyz::AutoSerialize + Copy,
{
    assert_eq!(
        shape.iter().product::<usize>(),
        data.len(),
        "npy shape and data disagree"
    );
    let mut bytes = Vec::new();
    {
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape)
            .writer(&mut bytes)
            .begin_nd()
            .map_err(|e| format(path, format!("cannot encode: {e}")))?;
        w.extend(data.iter().copied())
            .map_err(|e| format(path, format!("cannot encode: {e}")))?;
        w.finish()
            .map_err(|e| format(path, format!("cannot encode: {e}")))?;
    }
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_clear_errors() {
        let dir = std::env::temp_dir().join(format!("unshuffle-npy-{}", std::process::id()));
        let p = dir.join("a.npy");
        write(&p, &[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let a = read_f32(&p, 2).unwrap();
        assert_eq!(a.shape, [2, 3]);
        assert_eq!(a.data[5], 6.0);
        let err = read_f32(&p, 3).unwrap_err().to_string();
        assert!(
            err.contains("a.npy") && err.contains("expected 3 dimensions"),
            "{err}"
        );
        let err = read::<u32>(&p, 2).unwrap_err().to_string();
        assert!(err.contains("expected dtype '<u4', found '<f4'"), "{err}");
        write(&p, &[1], &[f32::NAN]).unwrap();
        assert!(read_f32(&p, 1)
            .unwrap_err()
            .to_string()
            .contains("not finite"));
        // The elements as they lie, every type the pipeline reads, odd lengths included.
        let ints: Vec<i32> = (0..1001).map(|i| i * 7919 - 3_000_000).collect();
        write(&p, &[7, 143], &ints).unwrap();
        assert_eq!(read::<i32>(&p, 2).unwrap().data, ints);
        let bytes: Vec<u8> = (0..=255).collect();
        write(&p, &[256], &bytes).unwrap();
        assert_eq!(read::<u8>(&p, 1).unwrap().data, bytes);
        // A file cut short by one element.
        let mut cut = std::fs::read(&p).unwrap();
        cut.pop();
        std::fs::write(&p, &cut).unwrap();
        let err = read::<u8>(&p, 1).unwrap_err().to_string();
        assert!(
            err.contains("a.npy") && err.contains("cannot read the elements"),
            "{err}"
        );
        std::fs::write(&p, b"garbage").unwrap();
        assert!(read_f32(&p, 1)
            .unwrap_err()
            .to_string()
            .contains("not a valid .npy"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
