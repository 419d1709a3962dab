//! The demo's run folder: a new one for each run, or `--output DIR`, refused when it holds
//! files unless `--force` clears a previous run's.

use std::path::{Path, PathBuf};

use teleop_common::exit::{CliError, CliResult};

/// What a demo writes into its folder, by name: what `--force` removes first, so a folder never
/// holds two runs' files (a failed run left its new log beside the old recordings).
fn is_run_file(name: &str) -> bool {
    const NAMES: [&str; 15] = [
        "master.csv",
        "slave.csv",
        "master.mcap",
        "slave.mcap",
        "run.mcap",
        "demo.png",
        "config.toml",
        "certs",
        "master.log",
        "slave.log",
        "netem.log",
        "plant-slave.log",
        "plant-master.log",
        "view.log",
        "view-client.log",
    ];
    NAMES.contains(&name)
}

/// Refuses an `--output` folder that holds files, or with `force` removes a previous run's.
pub fn clear_run_folder(out: &Path, force: bool) -> CliResult {
    let fail = |e: std::io::Error| CliError::bad_input(format!("--output {}: {e}", out.display()));
    let entries: Vec<_> = std::fs::read_dir(out)
        .map_err(fail)?
        .collect::<Result<_, _>>()
        .map_err(fail)?;
    if entries.is_empty() {
        return Ok(());
    }
    if !force {
        return Err(CliError::bad_input(format!(
            "--output {}: the folder holds files already (a previous run's?); give a new folder, or --force to replace a run's files there",
            out.display()
        )));
    }
    for e in entries {
        let name = e.file_name().to_string_lossy().into_owned();
        if !is_run_file(&name) {
            continue;
        }
        let path = e.path();
        let removed = if e.file_type().is_ok_and(|t| t.is_dir()) {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed.map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))?;
    }
    Ok(())
}

/// A run folder of its own under `parent`: `demo-<unix time>`, or `demo-<unix time>-N` when a
/// demo started in the same second has that one (`create_dir` decides, so two demos never
/// share a folder and overwrite each other's logs).
pub fn new_run_folder(parent: &Path) -> CliResult<PathBuf> {
    std::fs::create_dir_all(parent)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", parent.display())))?;
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    for n in 1..=1000 {
        let name = match n {
            1 => format!("demo-{secs}"),
            _ => format!("demo-{secs}-{n}"),
        };
        let dir = parent.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(CliError::bad_input(format!("{}: {e}", dir.display()))),
        }
    }
    Err(CliError::failure(format!(
        "{}: no free demo-{secs}-N folder in 1000 tries",
        parent.display()
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_out_folder_with_files_is_refused_or_with_force_cleared_of_a_runs_files() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path();
        clear_run_folder(out, false).unwrap(); // empty: fine
        std::fs::write(out.join("slave.csv"), "old").unwrap();
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        std::fs::write(out.join("mine.csv"), "mine").unwrap();
        std::fs::create_dir(out.join("certs")).unwrap();
        std::fs::write(out.join("certs").join("ca.pem"), "x").unwrap();
        let e = clear_run_folder(out, false).unwrap_err().to_string();
        assert!(
            e.contains("holds files already") && e.contains("--force"),
            "{e}"
        );
        assert!(
            out.join("slave.csv").exists(),
            "refused, and nothing removed"
        );
        clear_run_folder(out, true).unwrap();
        assert!(!out.join("slave.csv").exists() && !out.join("certs").exists());
        assert_eq!(
            std::fs::read_to_string(out.join("notes.txt")).unwrap(),
            "mine"
        );
        assert!(
            out.join("mine.csv").exists(),
            "only the names a demo writes go"
        );
    }

    #[test]
    fn demos_started_in_one_second_get_folders_of_their_own() {
        let d = tempfile::tempdir().unwrap();
        let parent = d.path().join("runs");
        let folders: Vec<PathBuf> = (0..3).map(|_| new_run_folder(&parent).unwrap()).collect();
        for (i, f) in folders.iter().enumerate() {
            assert!(f.is_dir(), "{f:?}");
            assert!(!folders[..i].contains(f), "{folders:?}");
        }
    }
}
