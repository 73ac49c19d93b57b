//! How the host shows and images each feedback law: the only law-specific
//! code of the host tools. The list of laws itself is sqdm-core's
//! ([`FeedbackParams::NAMES`]).

use sqdm_core::{FeedbackParams, FeedforwardSource};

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

/// Whether the law called `name` tells its on-point bias: sqdm-core's
/// [`FeedbackParams::tells_on_point`] of the law's defaults (the answer
/// is the law's, not its parameters').
pub fn tells_on_point(name: &str) -> bool {
    FeedbackParams::default_for(name, sqdm_core::Dip::Negative, 5e-3)
        .is_some_and(|p| p.tells_on_point())
}

/// What to warn of when the feedforward predicts from every pass (source
/// `predicted`) on laws among `laws` that tell no on-point bias (ESC,
/// STC): the predictor then learns their lagging bias, and on the island
/// it did no better than the previous pass. `None` with another source or when
/// every law tells it. One text for `sqdm simulate`, `sqdm pil`, `sqdm ctl
/// set`/`select` and the console, each of which names its own setting
/// before it.
pub fn predictor_warning<'a>(
    source: FeedforwardSource,
    laws: impl IntoIterator<Item = &'a str>,
) -> Option<String> {
    if source != FeedforwardSource::Predicted {
        return None;
    }
    let mut blind: Vec<&str> = Vec::new();
    for name in laws {
        if !tells_on_point(name) && !blind.contains(&name) {
            blind.push(name);
        }
    }
    if blind.is_empty() {
        return None;
    }
    Some(format!(
        "{} {} no on-point bias, so the predictor learns {} lagging bias (on the island \
         no better than the previous pass; README, \"A feedforward that predicts\")",
        blind.join(", "),
        if blind.len() == 1 { "tells" } else { "tell" },
        if blind.len() == 1 { "its" } else { "their" },
    ))
}

/// [`predictor_warning`] for a board's parameters: the running dip's law
/// and, scanning both, the second's.
pub fn board_predictor_warning(p: &sqdm_hal::protocol::BoardParams) -> Option<String> {
    let laws = std::iter::once(p.controller.feedback.name())
        .chain(p.interleave.map(|i| i.controller.feedback.name()));
    predictor_warning(p.controller.feedforward.source, laws)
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

    #[test]
    fn the_predictor_warning_names_exactly_the_laws_core_says_are_blind() {
        use sqdm_core::Dip;
        // The core's rule, on either dip's defaults.
        for n in FeedbackParams::NAMES {
            let p = FeedbackParams::default_for(n, Dip::Positive, 5e-3).unwrap();
            assert_eq!(tells_on_point(n), p.tells_on_point(), "{n}");
            let w = predictor_warning(FeedforwardSource::Predicted, [n]);
            assert_eq!(w.is_some(), !p.tells_on_point(), "{n}");
        }
        // Another source never warns; each blind law is named once.
        for source in [
            FeedforwardSource::PreviousPass,
            FeedforwardSource::SameDirection,
            FeedforwardSource::BothPasses,
        ] {
            assert_eq!(predictor_warning(source, ["esc", "stc"]), None);
        }
        let w = predictor_warning(
            FeedforwardSource::Predicted,
            ["esc", "tracker", "stc", "esc"],
        )
        .unwrap();
        assert!(w.starts_with("esc, stc tell no on-point bias"), "{w}");
        assert_eq!(
            predictor_warning(FeedforwardSource::Predicted, ["tracker"]),
            None
        );
    }
}
