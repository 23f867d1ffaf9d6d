//! Mesh file formats: the only module that touches files of meshes.
//!
//! Files are written through [`write_atomic`] so that a failed write never leaves a partial
//! file behind.

use std::io::{BufWriter, Write};
use std::path::Path;

use crate::error::{Error, Result};

/// Writes a file atomically: `f` writes into a buffered temporary file in `path`'s directory,
/// which replaces `path` only once `f` succeeded and the data is flushed and synced. On any
/// failure the temporary file is removed and an existing file at `path` is left untouched.
///
/// On Unix the new file gets the usual permissions (`0o666` less the umask), not the private
/// mode of temporary files.
pub fn write_atomic(path: &Path, f: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    let mut builder = tempfile::Builder::new();
    builder.prefix(".p2v-").suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let tmp = builder.tempfile_in(dir).map_err(|e| Error::io(path, e))?;
    let mut out = BufWriter::new(tmp);
    f(&mut out)?;
    let tmp = out.into_inner().map_err(|e| Error::io(path, e.into_error()))?;
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_atomic_write_leaves_no_trace() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("out.p2v");
        let fail = |w: &mut dyn Write| -> Result<()> {
            w.write_all(b"partial").map_err(|e| Error::io(Path::new("out.p2v"), e))?;
            Err(Error::token("deliberate failure"))
        };
        assert!(write_atomic(&path, fail).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 0);

        std::fs::write(&path, b"old").expect("write old");
        assert!(write_atomic(&path, fail).is_err());
        assert_eq!(std::fs::read(&path).expect("read old"), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);

        write_atomic(&path, |w| w.write_all(b"new").map_err(|e| Error::io(&path, e)))
            .expect("write new");
        assert_eq!(std::fs::read(&path).expect("read new"), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);
    }
}
