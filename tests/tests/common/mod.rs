//! Set-up shared by the workspace tests that record from the emulated
//! board.

use std::time::Duration;

use sqdm_hal::protocol::BoardParams;
use sqdm_host::link::{record, Client, LinkError, RecordOptions, Recording};

/// The board set up over the link with `params` (a SetParams), armed at
/// its operating point, the feedforward on before the start, and `lines`
/// lines after `lead_in_lines` recorded into `dir` from the start (no
/// reconnect; `limit` on the whole recording).
pub fn set_up_and_record(
    c: &mut Client,
    params: BoardParams,
    dir: &std::path::Path,
    lines: u32,
    lead_in_lines: u32,
    limit: Duration,
) -> Result<Recording, LinkError> {
    c.set_params(params)?;
    c.arm(None)?;
    c.set_feedforward(true)?;
    record(
        c,
        &mut || Err(LinkError::Invalid("no reconnect in this test".into())),
        &RecordOptions {
            out: dir.to_path_buf(),
            lines,
            lead_in_lines,
            decimation: 0,
            limit,
            start: true,
        },
    )
}
