//! A board's parameters by name, as `sqdm ctl get/set` and the console show
//! and edit them. The names are sqdm-core's own (its errors name fields the
//! same way): `ts`, `dip`, `law`, `tracker.bandwidth`, `esc.gain`,
//! `stc.reference.dip_widths`, `feedforward.window`, `limits.slew_rate`,
//! `spectrum.c1`, `dips.v_neg`. They come from serde, so a new field of a
//! core type appears here by itself.
//!
//! The wire carries the law that runs and only its parameters, so:
//!
//! * `law NAME` switches the law, with sqdm-core's defaults for the dip
//!   ([`FeedbackParams::default_for`]);
//! * `dip neg|pos` switches the dip and resets the law's parameters to
//!   their defaults for it (the sign of a gain or an offset belongs to one
//!   dip); later names in the same `set` change them;
//! * a parameter of a law that is not running is refused, naming the law
//!   that runs and how to switch.

use serde_json::{Map, Value};
use sqdm_core::{Dip, FeedbackParams};
use sqdm_hal::protocol::BoardParams;

use super::error::LinkError;

/// The JSON tree of `p` (every `f32` as its shortest decimal).
fn tree(p: &BoardParams) -> Result<Value, LinkError> {
    let text = serde_json::to_string(p).map_err(|e| LinkError::Invalid(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| LinkError::Invalid(e.to_string()))
}

fn leaves(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Object(map) => {
            for (k, child) in map {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&p, child, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

/// The flat name of a path in the JSON tree of [`BoardParams`].
fn flat(path: &str) -> String {
    for (from, to) in [
        ("controller.feedback.", ""),
        ("controller.", ""),
        ("model.", ""),
    ] {
        if let Some(rest) = path.strip_prefix(from) {
            return format!("{to}{rest}");
        }
    }
    path.to_string()
}

/// Every parameter of `p` by name with its value, `law` first.
pub fn named_values(p: &BoardParams) -> Result<Vec<(String, Value)>, LinkError> {
    let mut raw = Vec::new();
    leaves("", &tree(p)?, &mut raw);
    let mut out = vec![(
        "law".to_string(),
        Value::String(p.controller.law().to_string()),
    )];
    out.extend(raw.into_iter().map(|(k, v)| (flat(&k), v)));
    Ok(out)
}

/// Every settable name of `p`.
pub fn names(p: &BoardParams) -> Vec<String> {
    named_values(p)
        .map(|v| v.into_iter().map(|(k, _)| k).collect())
        .unwrap_or_default()
}

/// The parameters by name, as one JSON object (`sqdm ctl get`).
pub fn as_json(p: &BoardParams) -> Result<Value, LinkError> {
    let mut m = Map::new();
    for (k, v) in named_values(p)? {
        m.insert(k, v);
    }
    Ok(Value::Object(m))
}

fn parse_value(text: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|_| Value::String(text.to_string()))
}

fn default_law(name: &str, dip: Dip, ts: f32) -> Result<FeedbackParams, LinkError> {
    FeedbackParams::default_for(name, dip, ts).ok_or_else(|| {
        LinkError::Invalid(format!(
            "law {name:?}: no such feedback law (use {})",
            FeedbackParams::NAMES.join(", ")
        ))
    })
}

/// `p` with parameter `name` set to `value` (JSON, or a bare word taken as
/// a string). Refuses unknown names (listing the known ones) and a
/// parameter of a law that is not running.
pub fn set(p: &BoardParams, name: &str, value: &str) -> Result<BoardParams, LinkError> {
    let mut p = *p;
    let dip = p.controller.dip;
    match name {
        "law" => {
            p.controller.feedback = default_law(value.trim_matches('"'), dip, p.controller.ts)?;
            return Ok(p);
        }
        "dip" => {
            let new: Dip = serde_json::from_value(parse_value(value))
                .map_err(|_| LinkError::Invalid(format!("dip = {value}: use neg or pos")))?;
            p.controller.dip = new;
            p.controller.feedback = default_law(p.controller.law(), new, p.controller.ts)?;
            return Ok(p);
        }
        _ => {}
    }
    let running = p.controller.law();
    if let Some((law, _)) = name.split_once('.') {
        if FeedbackParams::NAMES.contains(&law) && law != running {
            return Err(LinkError::Invalid(format!(
                "{name}: the board runs the {running} law, not {law}; switch first (sqdm ctl set law {law}), then set its parameters"
            )));
        }
    }
    // The tree path of the flat name.
    let path = if FeedbackParams::NAMES
        .iter()
        .any(|l| name.starts_with(&format!("{l}.")))
    {
        format!("controller.feedback.{name}")
    } else if name.starts_with("spectrum.") || name.starts_with("dips.") {
        format!("model.{name}")
    } else {
        format!("controller.{name}")
    };
    let mut t = tree(&p)?;
    let mut node = &mut t;
    for key in path.split('.') {
        node = match node.get_mut(key) {
            Some(n)
                if !matches!(n, Value::Null) || key == path.rsplit('.').next().unwrap_or("") =>
            {
                n
            }
            _ => {
                return Err(LinkError::Invalid(format!(
                    "unknown parameter {name:?} (known: {})",
                    names(&p).join(", ")
                )))
            }
        };
    }
    // A group may be switched off as a whole where the core's type has it
    // optional (`tracker.adaptive null`: a fixed bandwidth); serde below
    // refuses null for any other group.
    if node.is_object() && !parse_value(value).is_null() {
        return Err(LinkError::Invalid(format!(
            "{name} is a group; set one of its members (known: {})",
            names(&p).join(", ")
        )));
    }
    *node = parse_value(value);
    serde_json::from_value(t)
        .map_err(|e| LinkError::Invalid(format!("{name} = {value}: {}", in_user_terms(&e))))
}

/// serde's message with its Rust integer type said as the range it allows
/// (`expected u16` means nothing to a lab scientist).
fn in_user_terms(e: &serde_json::Error) -> String {
    let text = e.to_string();
    for (ty, range) in [
        ("u8", "0 … 255"),
        ("u16", "0 … 65535"),
        ("u32", "0 … 4294967295"),
    ] {
        let rust = format!("expected {ty}");
        if text.contains(&rust) {
            return text.replace(&rust, &format!("expected a whole number in {range}"));
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    fn board() -> BoardParams {
        BoardParams::tracker(Dip::Negative, 600.0, 20)
    }

    #[test]
    fn names_are_the_cores_and_the_law_comes_first() {
        let n = names(&board());
        assert_eq!(n[0], "law");
        for want in [
            "ts",
            "dip",
            "tracker.bandwidth",
            "tracker.offset_widths",
            "feedforward.window",
            "limits.slew_rate",
            "spectrum.c1",
            "dips.v_neg",
        ] {
            assert!(n.iter().any(|x| x == want), "{want} missing from {n:?}");
        }
        assert_eq!(as_json(&board()).unwrap()["law"], "tracker");
    }

    #[test]
    fn the_turn_budget_is_set_by_name_and_its_range_said_when_refused() {
        let p = set(&board(), "feedforward.turn_bins_per_sample", "16").unwrap();
        assert_eq!(p.controller.feedforward.turn_bins_per_sample, 16);
        for bad in ["70000", "-1", "2.5", "fast", "\"\""] {
            let e = set(&board(), "feedforward.turn_bins_per_sample", bad)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with(&format!("feedforward.turn_bins_per_sample = {bad}:")),
                "{e}"
            );
            assert!(!e.contains("u16"), "{e}");
        }
        let e = set(&board(), "feedforward.turn_bins_per_sample", "70000")
            .unwrap_err()
            .to_string();
        assert!(e.contains("0 … 65535"), "{e}");
    }

    #[test]
    fn the_on_point_corner_is_set_by_name() {
        let p = set(&board(), "tracker.on_point_corner", "1.75").unwrap();
        match p.controller.feedback {
            FeedbackParams::Tracker(t) => assert_eq!(t.on_point_corner, 1.75),
            other => panic!("{other:?}"),
        }
        assert!(names(&p).iter().any(|n| n == "tracker.on_point_corner"));
    }

    #[test]
    fn the_adaptive_bandwidth_is_set_by_member_switched_off_and_on() {
        let tracker = |p: &BoardParams| match p.controller.feedback {
            FeedbackParams::Tracker(t) => t,
            other => panic!("{other:?}"),
        };
        let p = set(&board(), "tracker.adaptive.bandwidth_min", "8").unwrap();
        assert_eq!(tracker(&p).adaptive.unwrap().bandwidth_min, 8.0);
        assert!(names(&p).iter().any(|n| n == "tracker.adaptive.lag_widths"));
        // Off: a fixed bandwidth; its members are then unknown names.
        let off = set(&p, "tracker.adaptive", "null").unwrap();
        assert_eq!(tracker(&off).adaptive, None);
        let e = set(&off, "tracker.adaptive.bandwidth_min", "8")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown parameter"), "{e}");
        // On again, as a whole; an incomplete or misspelt group is refused.
        let on = set(
            &off,
            "tracker.adaptive",
            r#"{"bandwidth_min": 5, "lag_widths": 0.05, "lookahead_s": 0.2, "full_at_widths": 0.1}"#,
        )
        .unwrap();
        assert_eq!(tracker(&on).adaptive.unwrap().bandwidth_min, 5.0);
        let e = set(&off, "tracker.adaptive", r#"{"bandwidth_min": 5}"#)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tracker.adaptive") && e.contains("lag_widths"),
            "{e}"
        );
        // A group the core does not have optional cannot be switched off.
        let e = set(&board(), "limits", "null").unwrap_err().to_string();
        assert!(e.starts_with("limits = null"), "{e}");
    }

    #[test]
    fn set_by_name_switches_laws_and_refuses_the_others() {
        let p = set(&board(), "tracker.bandwidth", "12").unwrap();
        let FeedbackParams::Tracker(t) = p.controller.feedback else {
            panic!()
        };
        assert_eq!(t.bandwidth, 12.0);
        let e = set(&board(), "esc.gain", "1e-5").unwrap_err().to_string();
        assert!(
            e.contains("runs the tracker law") && e.contains("set law esc"),
            "{e}"
        );
        let p = set(&board(), "law", "esc").unwrap();
        assert_eq!(p.controller.law(), "esc");
        assert!(set(&p, "esc.gain", "1e-5").is_ok());
        let p = set(&board(), "dip", "pos").unwrap();
        assert_eq!(p.controller.dip, Dip::Positive);
        assert_eq!(
            p.controller.feedback,
            FeedbackParams::default_for("tracker", Dip::Positive, p.controller.ts).unwrap()
        );
        let e = set(&board(), "law", "pid").unwrap_err().to_string();
        assert!(e.contains("esc, stc, tracker"), "{e}");
        let e = set(&board(), "tracker.bandwdith", "1")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown parameter") && e.contains("tracker.bandwidth"),
            "{e}"
        );
        let e = set(&board(), "limits", "1").unwrap_err().to_string();
        assert!(e.contains("is a group"), "{e}");
        let p = set(&board(), "spectrum.c1", "-1.25").unwrap();
        assert_eq!(p.model.spectrum.c1, -1.25);
    }
}
