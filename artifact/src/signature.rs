//! Artifact signatures: ed25519 over the sealed `manifest.json`, exactly as written.
//!
//! The manifest hashes every other file and itself, so one signature over its bytes covers
//! the whole artifact. `monolift-compile package --sign KEY` writes `signature.json` beside
//! it (not listed in the manifest: it is made after sealing); `monolift-compile keygen`
//! makes the key pair. A signature file that is present but does not verify is an error
//! at load, whatever the caller trusts; `--trusted-key` (files of hex public keys, or
//! directories of `*.pub` files) makes an unsigned artifact, or one signed by any other
//! key, an error too.
//!
//! Key files hold hex: the secret key file the 32-byte seed (written 0600), the public one
//! the 32-byte verifying key.

use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature as Sig, Signer, SigningKey, Verifier, VerifyingKey};
use serde::{Deserialize, Serialize};

pub const SIGNATURE_FILE: &str = "signature.json";
pub const ALGORITHM: &str = "ed25519";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SignatureFile {
    pub algorithm: String,
    /// Hex of the 32-byte ed25519 verifying key.
    pub public_key: String,
    /// Hex of the 64-byte signature over `manifest.json`'s bytes.
    pub signature: String,
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex<const N: usize>(s: &str, what: &str) -> Result<[u8; N], String> {
    let s = s.trim();
    if s.len() != 2 * N || !s.bytes().all(|c| c.is_ascii_hexdigit()) {
        return Err(format!("{what}: expected {} hex digits", 2 * N));
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).map_err(|e| format!("{what}: {e}"))?;
    }
    Ok(out)
}

/// A new key pair: `out` (secret seed, mode 0600) and `out.pub`. Refuses to overwrite.
pub fn keygen(out: &Path) -> Result<String, String> {
    use std::io::{Read, Write};
    let public = pub_path(out);
    for p in [out, public.as_path()] {
        if p.exists() {
            return Err(format!("{}: exists; not overwriting a key", p.display()));
        }
    }
    let mut seed = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut seed))
        .map_err(|e| format!("/dev/urandom: {e}"))?;
    let key = SigningKey::from_bytes(&seed);
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    let mut f = opts.open(out).map_err(|e| format!("{}: {e}", out.display()))?;
    f.write_all(format!("{}\n", hex(&seed)).as_bytes())
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let pk = hex(key.verifying_key().as_bytes());
    std::fs::write(&public, format!("{pk}\n")).map_err(|e| format!("{}: {e}", public.display()))?;
    Ok(pk)
}

fn pub_path(secret: &Path) -> PathBuf {
    let mut s = secret.as_os_str().to_owned();
    s.push(".pub");
    PathBuf::from(s)
}

/// Sign `manifest` (the sealed manifest's bytes) with the secret key in `key_file`.
pub fn sign(manifest: &[u8], key_file: &Path) -> Result<SignatureFile, String> {
    let text = std::fs::read_to_string(key_file).map_err(|e| format!("{}: {e}", key_file.display()))?;
    let seed: [u8; 32] = unhex(&text, &key_file.display().to_string())?;
    let key = SigningKey::from_bytes(&seed);
    Ok(SignatureFile {
        algorithm: ALGORITHM.into(),
        public_key: hex(key.verifying_key().as_bytes()),
        signature: hex(&key.sign(manifest).to_bytes()),
    })
}

/// Check `dir/signature.json` against `manifest` (its bytes): `Ok(None)` if there is none,
/// `Ok(Some(public key hex))` if it verifies, else what is wrong.
pub fn check(dir: &Path, manifest: &[u8]) -> Result<Option<String>, String> {
    let path = dir.join(SIGNATURE_FILE);
    let meta = match std::fs::symlink_metadata(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("cannot read: {e}")),
        Ok(m) => m,
    };
    if !meta.is_file() || meta.len() > 4096 {
        return Err("not a regular file of at most 4 KiB".into());
    }
    let text = std::fs::read_to_string(&path).map_err(|e| format!("cannot read: {e}"))?;
    let s: SignatureFile = serde_json::from_str(&text).map_err(|e| format!("not a signature file: {e}"))?;
    if s.algorithm != ALGORITHM {
        return Err(format!(
            "algorithm {:?}, this runtime verifies {ALGORITHM:?}",
            s.algorithm
        ));
    }
    let pk =
        VerifyingKey::from_bytes(&unhex::<32>(&s.public_key, "public_key")?).map_err(|e| format!("public_key: {e}"))?;
    let sig = Sig::from_bytes(&unhex::<64>(&s.signature, "signature")?);
    pk.verify(manifest, &sig)
        .map_err(|_| "the signature does not match manifest.json (edited after signing, or forged)".to_string())?;
    Ok(Some(hex(pk.as_bytes())))
}

/// The public keys in `paths`: files holding one hex key each, or directories whose
/// `*.pub` files do.
pub fn trusted_keys(paths: &[PathBuf]) -> Result<Vec<String>, String> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut pubs: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| format!("{}: {e}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "pub"))
                .collect();
            if pubs.is_empty() {
                return Err(format!("{}: no *.pub key files in this directory", p.display()));
            }
            pubs.sort();
            files.extend(pubs);
        } else {
            files.push(p.clone());
        }
    }
    files
        .iter()
        .map(|f| {
            let text = std::fs::read_to_string(f).map_err(|e| format!("{}: {e}", f.display()))?;
            let k = unhex::<32>(&text, &f.display().to_string())?;
            VerifyingKey::from_bytes(&k).map_err(|e| format!("{}: {e}", f.display()))?;
            Ok(hex(&k))
        })
        .collect()
}
