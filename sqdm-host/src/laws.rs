//! How the host shows and images each feedback law: the only law-specific
//! code of the host tools. The list of laws itself is sqdm-core's
//! ([`FeedbackParams::NAMES`]).

use sqdm_core::FeedbackParams;

/// The label of law `name` in tables and figure legends.
pub fn label(name: &str) -> &'static str {
    match name {
        "esc" => "ESC",
        "stc" => "STC",
        "tracker" => "tracker",
        _ => "?",
    }
}

/// Which passes a law's dip map is imaged from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ImagePasses {
    /// The forward passes (the paper's convention).
    Forward,
    /// The mean of the forward and the backward pass of each line, whose
    /// tracking lags point opposite ways and cancel to first order.
    Both,
}

/// The passes law `law` is imaged from: the paper's laws as the paper did,
/// the tracker from both (part of its method).
pub fn image_passes(law: &FeedbackParams) -> ImagePasses {
    match law {
        FeedbackParams::Esc(_) | FeedbackParams::Stc(_) => ImagePasses::Forward,
        FeedbackParams::Tracker(_) => ImagePasses::Both,
    }
}

/// Checks a comma-separated list of law names (`esc,tracker`, or `all`).
pub fn parse_list(text: &str) -> Result<Vec<&'static str>, String> {
    if text.trim() == "all" {
        return Ok(FeedbackParams::NAMES.to_vec());
    }
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim) {
        let Some(name) = FeedbackParams::NAMES.iter().find(|n| **n == part) else {
            return Err(format!(
                "{part:?} is no feedback law (use {} or all)",
                FeedbackParams::NAMES.join(", ")
            ));
        };
        if !out.contains(name) {
            out.push(*name);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_core_law_has_a_label_and_lists_parse() {
        for n in FeedbackParams::NAMES {
            assert_ne!(label(n), "?");
        }
        assert_eq!(parse_list("all").unwrap(), FeedbackParams::NAMES.to_vec());
        assert_eq!(parse_list("tracker, esc").unwrap(), ["tracker", "esc"]);
        assert!(parse_list("pid").unwrap_err().contains("pid"));
    }
}
