//! Untrusted artifacts through the runtime's loader: a manifest and the model files it
//! names, together. Input: length-prefixed segments (u32 LE length, then bytes): the
//! manifest JSON, then one model file per entry of `models` (full, encoder, temporal,
//! depth, teacher; missing ones are empty). Like an attacker who can write the artifact,
//! the harness fixes the listed files' hashes and re-seals a manifest that parses, so
//! the bounds, the models' decoding and the interface checks are all reached. Any panic,
//! overflow or abort is a bug; errors are the expected outcome.
#![no_main]

use libfuzzer_sys::fuzz_target;
use monolift_artifact::manifest::{FileEntry, Manifest};
use monolift_artifact::{hash::sha256_bytes, Artifact};

fn segments(mut data: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    while data.len() >= 4 && out.len() < 8 {
        let n = (u32::from_le_bytes([data[0], data[1], data[2], data[3]]) as usize).min(data.len() - 4);
        out.push(&data[4..4 + n]);
        data = &data[4 + n..];
    }
    out
}

fn dir() -> &'static std::path::Path {
    static D: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    D.get_or_init(|| {
        let base = if std::path::Path::new("/dev/shm").is_dir() {
            "/dev/shm"
        } else {
            "/tmp"
        };
        let d = std::path::PathBuf::from(base).join(format!("monolift-fuzz-artifact-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

fuzz_target!(|data: &[u8]| {
    let segs = segments(data);
    let Some(manifest) = segs.first() else { return };
    let d = dir();
    for e in std::fs::read_dir(d).unwrap().flatten() {
        let _ = std::fs::remove_file(e.path());
    }
    let text = match serde_json::from_slice::<Manifest>(manifest) {
        Ok(mut m) => {
            let files: Vec<String> = m.models.all().iter().map(|(_, s)| s.file.clone()).collect();
            for (i, f) in files.iter().enumerate() {
                // only plain names are written; the loader refuses the others before reading
                if f.is_empty() || f.contains('/') || f.contains('\\') || f == ".." || f == "." || f == "manifest.json"
                {
                    continue;
                }
                let bytes = segs.get(i + 1).copied().unwrap_or(&[]);
                let _ = std::fs::write(d.join(f), bytes);
                m.files.insert(
                    f.clone(),
                    FileEntry {
                        sha256: sha256_bytes(bytes),
                        bytes: bytes.len() as u64,
                    },
                );
            }
            m.seal();
            serde_json::to_vec(&m).unwrap()
        }
        Err(_) => manifest.to_vec(),
    };
    std::fs::write(d.join("manifest.json"), text).unwrap();
    if let Ok(a) = Artifact::load(d) {
        let _ = a.require_trusted(&[]);
        let _ = a.instruction("x");
    }
});
