//! The staging of a recording's file: written unnamed (or under a temporary name) in its
//! target's folder, and put in the target's place only when the run starts.

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::output_path::write_target;

/// Where a staged recording goes when the run starts.
pub(super) enum Place {
    /// Written in place (a device, a FIFO), or already placed.
    Itself,
    /// An unnamed file in the target's folder (Linux `O_TMPFILE`; a duplicate of the
    /// writer's descriptor): it gets a name only when placed, so a process killed before its
    /// first row leaves nothing behind.
    Unnamed(File, PathBuf),
    /// A named temporary file beside the target, where the folder's file system has no
    /// unnamed files.
    Named(tempfile::TempPath, PathBuf),
}

impl Place {
    /// Puts the staged file in its target's place, once: afterwards it is [`Place::Itself`].
    pub(super) fn place(&mut self) -> Result<(), String> {
        match std::mem::replace(self, Place::Itself) {
            Place::Itself => Ok(()),
            Place::Unnamed(file, target) => {
                name_and_place(&file, &target).map_err(|e| e.to_string())
            }
            Place::Named(tmp, target) => tmp.persist(&target).map_err(|e| e.error.to_string()),
        }
    }
}

/// The file to write `path`'s recording to, and where to put it when the run starts: a new
/// file in the target's folder (an existing target's permissions kept; a symbolic link
/// followed, so the file it points to is replaced), or a device, FIFO or other non-regular
/// file itself, opened for writing as `File::create` would.
pub(super) fn stage(path: &Path) -> std::io::Result<(File, Place)> {
    let target = write_target(path);
    let existing = std::fs::metadata(&target).ok();
    if existing.as_ref().is_some_and(|m| !m.is_file()) {
        return Ok((File::options().write(true).open(&target)?, Place::Itself));
    }
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    // Read too: a CSV cut back after a write error finds its last whole row.
    let unnamed = File::options()
        .read(true)
        .write(true)
        .custom_flags(libc::O_TMPFILE)
        .mode(0o666)
        .open(dir);
    let (file, place) = match unnamed.and_then(|f| Ok((f.try_clone()?, f))) {
        Ok((file, kept)) => (file, Place::Unnamed(kept, target)),
        Err(_) => {
            let tmp = tempfile::Builder::new()
                .prefix(".rec")
                .permissions(std::fs::Permissions::from_mode(0o666))
                .tempfile_in(dir)?;
            let (file, tmp_path) = tmp.into_parts();
            (file, Place::Named(tmp_path, target))
        }
    };
    if let Some(m) = existing {
        file.set_permissions(m.permissions())?;
    }
    Ok((file, place))
}

/// Gives an unnamed file a name beside `target` and renames it over `target`.
fn name_and_place(file: &File, target: &Path) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let dir = target.parent().unwrap_or(Path::new("."));
    let fd = file.as_raw_fd();
    let mut last = std::io::Error::from(std::io::ErrorKind::AlreadyExists);
    for attempt in 0..16u32 {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let name = dir.join(format!(".rec{}-{nanos:x}-{attempt}", std::process::id()));
        match link_descriptor(fd, &name) {
            Ok(()) => {
                return std::fs::rename(&name, target).inspect_err(|_| {
                    let _ = std::fs::remove_file(&name);
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = e,
            Err(e) => return Err(e),
        }
    }
    Err(last)
}

/// `linkat` of an open descriptor through `/proc/self/fd` (how `open(2)` says to name an
/// `O_TMPFILE` file without privileges); std's `hard_link` does not follow that link.
#[allow(unsafe_code)]
fn link_descriptor(fd: std::os::fd::RawFd, at: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let from = std::ffi::CString::new(format!("/proc/self/fd/{fd}"))?;
    let to = std::ffi::CString::new(at.as_os_str().as_bytes())?;
    // SAFETY: both are valid NUL-terminated paths that outlive the call; linkat only reads them.
    let r = unsafe {
        libc::linkat(
            libc::AT_FDCWD,
            from.as_ptr(),
            libc::AT_FDCWD,
            to.as_ptr(),
            libc::AT_SYMLINK_FOLLOW,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}
