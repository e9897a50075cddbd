//! `.npy` arrays (numpy's format, little-endian, C order) through the npyz crate, with the
//! checks the pipeline needs: dtype and rank, and errors that name the file.

use super::write_atomic;
use crate::error::{Error, Result};
use npyz::WriterBuilder;
use std::io::{Read, Seek};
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

/// The most bytes of a header read (numpy writes them under 4 KiB).
const MAX_HEADER: u64 = 1 << 20;

/// An array file whose header passed every check: its shape, and where its elements start.
struct Opened {
    file: std::fs::File,
    shape: Vec<usize>,
    /// The byte offset of the first element.
    start: u64,
}

/// Opens an array of element type `T` and rank `rank` and checks its header: dtype, rank, C
/// order, and a shape the file's bytes hold (npyz multiplies a shape out with wrapping
/// arithmetic, so this is checked before anything is allocated).
fn open<T: npyz::AutoSerialize>(path: &Path, rank: usize) -> Result<Opened> {
    let mut file = std::fs::File::open(path).map_err(Error::io(path))?;
    let meta = file.metadata().map_err(Error::io(path))?;
    if !meta.is_file() {
        return Err(format(
            path,
            "not a regular file (a pipe or a device): arrays are read by seeking",
        ));
    }
    let len = meta.len();
    let mut head = Vec::new();
    (&mut file)
        .take(MAX_HEADER)
        .read_to_end(&mut head)
        .map_err(Error::io(path))?;
    // npyz multiplies the header's shape out (its strides too) with unchecked arithmetic,
    // which panics in a debug build: a shape whose nonzero dimensions overflow is refused
    // before it sees the header.
    if let Some(shape) = header_shape(&head) {
        let nonzero = shape
            .iter()
            .filter(|&&d| d != 0)
            .try_fold(std::mem::size_of::<T>() as u64, |n, &d| n.checked_mul(d));
        if nonzero.is_none() {
            return Err(format(path, format!("shape {shape:?} does not fit memory")));
        }
    }
    let mut rest = &head[..];
    let header = npyz::NpyHeader::from_reader(&mut rest)
        .map_err(|e| format(path, format!("not a valid .npy file: {e}")))?;
    let start = (head.len() - rest.len()) as u64;
    let npy = npyz::NpyFile::with_header(header, rest);
    let shape: Vec<usize> = npy
        .shape()
        .iter()
        .map(|&d| usize::try_from(d))
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| format(path, format!("shape {:?} does not fit memory", npy.shape())))?;
    // Every product of dimensions taken below (a row's elements, the whole) fits.
    let nonzero = shape
        .iter()
        .try_fold(std::mem::size_of::<T>(), |n, &d| n.checked_mul(d.max(1)));
    if nonzero.is_none() {
        return Err(format(path, format!("shape {shape:?} does not fit memory")));
    }
    let need = std::mem::size_of::<T>() * shape.iter().product::<usize>();
    let after = len.saturating_sub(start);
    if need as u64 > after {
        return Err(format(
            path,
            format!(
                "cannot read the elements: shape {shape:?} needs {need} bytes, the file \
                 holds {after} after its header"
            ),
        ));
    }
    if shape.len() != rank {
        return Err(format(
            path,
            format!("expected {rank} dimensions, found shape {shape:?}"),
        ));
    }
    if npy.order() != npyz::Order::C {
        return Err(format(
            path,
            "Fortran-ordered arrays are not supported; save with C order",
        ));
    }
    let want = T::default_dtype();
    if npy.dtype() != want {
        return Err(format(
            path,
            format!(
                "expected dtype {}, found {}",
                want.descr(),
                npy.dtype().descr()
            ),
        ));
    }
    Ok(Opened { file, shape, start })
}

/// The shape of an array of element type `T` and rank `rank`, its header checked as `read`
/// checks it; the elements are not read.
pub fn shape<T: npyz::AutoSerialize>(path: &Path, rank: usize) -> Result<Vec<usize>> {
    open::<T>(path, rank).map(|o| o.shape)
}

/// Reads an array of element type `T` (`f32`, `u32`, `i32`, `u8`) and rank `rank`.
pub fn read<T>(path: &Path, rank: usize) -> Result<Array<T>>
where
    T: npyz::AutoSerialize + bytemuck::Pod,
{
    read_every(path, rank, 1)
}

/// Reads rows 0, `stride`, 2 `stride`, ... of an array's first axis (`stride` 1: the whole
/// array), and only those rows' bytes: a recording of thousands of frames is thinned without
/// being held whole.
pub fn read_every<T>(path: &Path, rank: usize, stride: usize) -> Result<Array<T>>
where
    T: npyz::AutoSerialize + bytemuck::Pod,
{
    assert!(stride >= 1, "a stride of at least 1");
    let Opened {
        mut file,
        mut shape,
        start,
    } = open::<T>(path, rank)?;
    let row: usize = shape.iter().skip(1).product();
    if let Some(rows) = shape.first_mut() {
        *rows = rows.div_ceil(stride);
    }
    let mut data = vec![T::zeroed(); shape.iter().product()];
    let row_bytes = (row * std::mem::size_of::<T>()) as u64;
    let failed = |e: std::io::Error| format(path, format!("cannot read the elements: {e}"));
    let mut read_at = |at: u64, into: &mut [T]| -> Result<()> {
        file.seek(std::io::SeekFrom::Start(at)).map_err(failed)?;
        file.read_exact(bytemuck::cast_slice_mut(into))
            .map_err(failed)
    };
    if stride == 1 || row == 0 {
        read_at(start, &mut data)?;
    } else {
        for (k, out) in data.chunks_mut(row).enumerate() {
            read_at(start + (k * stride) as u64 * row_bytes, out)?;
        }
    }
    // The dtype is the machine's own (checked): the bytes are the elements as they lie.
    Ok(Array { shape, data })
}

/// The `'shape': (..)` of a `.npy` header, if the header has one that parses (a malformed
/// header is left to npyz to describe).
fn header_shape(bytes: &[u8]) -> Option<Vec<u64>> {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(4096)]);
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
        // Shapes whose products overflow (even beside a zero dimension) are refused before
        // npyz multiplies them out.
        for shape in [
            "(4611686018427387904, 4, 24)",
            "(0, 8589934592, 4294967296)",
        ] {
            let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
            let mut header = format!("{dict:<117}\n");
            header.truncate(118);
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            bytes.extend((header.len() as u16).to_le_bytes());
            bytes.extend(header.as_bytes());
            std::fs::write(&p, &bytes).unwrap();
            let err = read_f32(&p, 3).unwrap_err().to_string();
            assert!(err.contains("does not fit memory"), "{shape}: {err}");
        }
        let err = read_f32(Path::new("/dev/null"), 1).unwrap_err().to_string();
        assert!(err.contains("not a regular file"), "{err}");
        // Every second row, read by seeking.
        let rows: Vec<f32> = (0..15).map(|i| i as f32).collect();
        write(&p, &[5, 3], &rows).unwrap();
        let a = read_every::<f32>(&p, 2, 2).unwrap();
        assert_eq!(a.shape, [3, 3]);
        assert_eq!(a.data, [0.0, 1.0, 2.0, 6.0, 7.0, 8.0, 12.0, 13.0, 14.0]);
        std::fs::write(&p, b"garbage").unwrap();
        assert!(read_f32(&p, 1)
            .unwrap_err()
            .to_string()
            .contains("not a valid .npy"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
