//! Where a write to an output path lands: the file at the end of its symbolic links (what the
//! recorder stages beside, and the command line's staged writes too).

use std::path::{Path, PathBuf};

/// The file a write to `path` lands in: through its symbolic links, as `File::create` goes,
/// including a dangling one (its file is created; the link stays).
pub fn write_target(path: &Path) -> PathBuf {
    if let Ok(p) = std::fs::canonicalize(path) {
        return p;
    }
    let mut p = path.to_path_buf();
    // As many links as the kernel follows (ELOOP beyond).
    for _ in 0..40 {
        let Ok(link) = std::fs::read_link(&p) else {
            break;
        };
        p = match p.parent() {
            Some(dir) if link.is_relative() => dir.join(link),
            _ => link,
        };
    }
    p
}
