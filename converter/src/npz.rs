//! Reading `.npz` files (numpy's `savez`: a zip of `.npy` members, stored uncompressed),
//! as written by `monolift_train export` for `golden.npz`. Only `verify` and the tests read
//! golden files, so this reader lives in the compiler, out of the edge binary.
//!
//! Supported `.npy`: format versions 1–3, C order, dtypes `<f4`, `|u1`, `<i8`.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use monolift_runtime::tensor::{Tensor, TensorData};

#[derive(Debug, thiserror::Error)]
pub enum NpzError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a readable npz (zip) file: {detail}")]
    Zip { path: PathBuf, detail: String },
    #[error("{path}: member {member}: {detail}")]
    Npy {
        path: PathBuf,
        member: String,
        detail: String,
    },
}

/// All arrays of an npz file, by name (the member name without `.npy`).
pub fn read_npz(path: &Path) -> Result<BTreeMap<String, Tensor>, NpzError> {
    let file = std::fs::File::open(path).map_err(|source| NpzError::Io {
        path: path.into(),
        source,
    })?;
    let zip_err = |e: zip::result::ZipError| NpzError::Zip {
        path: path.into(),
        detail: e.to_string(),
    };
    let mut archive = zip::ZipArchive::new(file).map_err(zip_err)?;
    let mut out = BTreeMap::new();
    for i in 0..archive.len() {
        let mut member = archive.by_index(i).map_err(zip_err)?;
        let name = member.name().to_string();
        let mut bytes = Vec::with_capacity(member.size() as usize);
        member.read_to_end(&mut bytes).map_err(|e| NpzError::Npy {
            path: path.into(),
            member: name.clone(),
            detail: e.to_string(),
        })?;
        let t = parse_npy(&bytes).map_err(|detail| NpzError::Npy {
            path: path.into(),
            member: name.clone(),
            detail,
        })?;
        out.insert(name.trim_end_matches(".npy").to_string(), t);
    }
    Ok(out)
}

/// Parse one `.npy` buffer.
pub fn parse_npy(b: &[u8]) -> Result<Tensor, String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not an .npy array (bad magic)".into());
    }
    let (hlen, start): (usize, usize) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => {
            if b.len() < 12 {
                return Err("truncated header".into());
            }
            (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = b
        .get(start..start.checked_add(hlen).ok_or("header length overflows")?)
        .ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let descr = dict_value(header, "descr").ok_or("header lacks 'descr'")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    if dict_value(header, "fortran_order").map(|v| v.trim()) != Some("False") {
        return Err("Fortran-order arrays are not supported".into());
    }
    let shape = parse_shape(header)?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("shape overflows")?;
    let data = &b[start + hlen..];
    let need = |size: usize| -> Result<&[u8], String> {
        let len = n.checked_mul(size).ok_or("size overflows")?;
        data.get(..len)
            .ok_or_else(|| format!("data holds {} bytes, shape {shape:?} needs {len}", data.len()))
    };
    let data = match descr {
        "<f4" => TensorData::F32(
            need(4)?
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        "|u1" => TensorData::U8(need(1)?.to_vec()),
        "<i8" => TensorData::I64(
            need(8)?
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        other => return Err(format!("unsupported dtype {other}")),
    };
    Ok(Tensor { shape, data })
}

fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find(',').unwrap_or(rest.len())
    };
    Some(&rest[..end])
}

fn parse_shape(header: &str) -> Result<Vec<usize>, String> {
    let v = dict_value(header, "shape").ok_or("header lacks 'shape'")?;
    let inner = v.trim().trim_start_matches('(').trim_end_matches(')');
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape entry {s:?}")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend((h.len() as u16).to_le_bytes());
        b.extend(h.as_bytes());
        b.extend(data);
        b
    }

    #[test]
    fn parses_f32_and_u8() {
        let d: Vec<u8> = [1.5f32, -2.0].iter().flat_map(|x| x.to_le_bytes()).collect();
        let t = parse_npy(&npy("<f4", "(2,)", &d)).unwrap();
        assert_eq!(t.shape, vec![2]);
        assert_eq!(t.as_f32().unwrap(), &[1.5, -2.0]);
        let t = parse_npy(&npy("|u1", "(1, 3)", &[7, 8, 9])).unwrap();
        assert_eq!(
            (t.shape.clone(), t.as_u8().unwrap().to_vec()),
            (vec![1, 3], vec![7, 8, 9])
        );
        let t = parse_npy(&npy("<f4", "()", &1.0f32.to_le_bytes())).unwrap();
        assert_eq!(t.shape, Vec::<usize>::new());
    }

    #[test]
    fn rejects_short_data_and_bad_magic() {
        assert!(parse_npy(&npy("<f4", "(4,)", &[0; 8]))
            .unwrap_err()
            .contains("needs 16"));
        assert!(parse_npy(b"garbage-bytes").unwrap_err().contains("magic"));
        assert!(parse_npy(&npy("<c8", "(1,)", &[0; 8]))
            .unwrap_err()
            .contains("unsupported dtype"));
    }
}
