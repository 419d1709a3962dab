//! What a recording carries besides its rows: the run's metadata entries and attached files.

use crate::mcap_record::Attachment;

/// What an MCAP recording carries besides the rows: the `run` metadata's entries (role,
/// pair, …) and the attached files (configuration, calibration).
#[derive(Debug, Clone, Default)]
pub struct RunInfo {
    pub info: Vec<(&'static str, String)>,
    pub attachments: Vec<Attachment>,
}
