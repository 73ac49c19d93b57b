//! Parameter sets: the controller parameters of both dips for every law,
//! as `sqdm simulate --params FILE` reads them, `sqdm tune` derives them
//! and the emulated board starts from them. Shared by the simulator, the
//! tuner, the board link and the console (none of them keeps its own).
//!
//! The laws are sqdm-core's [`FeedbackParams`]; a set holds, per dip, the
//! parameters of the laws given explicitly ([`LawSet`], a JSON object keyed
//! by law name). A law that is not given takes sqdm-core's default for the
//! scan ([`FeedbackParams::default_for_scan`]: Tab. III for ESC and STC,
//! the tracker's bandwidth scheduled by scan speed).

use std::path::Path;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use sqdm_core::{
    ControllerParams, Dip, EscParams, FeedbackParams, FeedforwardParams, FeedforwardSource,
    GainCompensation, LimitParams, StcParams,
};

/// Why a parameter set could not be read or used.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    /// The file could not be read.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The JSON is malformed or has a wrong field (with its position).
    #[error("{path}:{line}:{column}: {message}")]
    Syntax {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// No such law.
    #[error("unknown feedback law {0:?} (known: esc, stc, tracker)")]
    UnknownLaw(String),
}

/// The parameters of the laws given for one dip (absent laws take
/// sqdm-core's defaults for the scan). As JSON: `{"esc": {…}, "tracker":
/// {…}}`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LawSet(Vec<FeedbackParams>);

impl LawSet {
    /// A set of the given laws (a later entry of a law replaces an earlier).
    pub fn new(laws: impl IntoIterator<Item = FeedbackParams>) -> Self {
        let mut s = Self::default();
        for p in laws {
            s.set(p);
        }
        s
    }

    /// The law called `name`, if given.
    pub fn get(&self, name: &str) -> Option<&FeedbackParams> {
        self.0.iter().find(|p| p.name() == name)
    }

    /// Gives (or replaces) a law's parameters.
    pub fn set(&mut self, params: FeedbackParams) {
        match self.0.iter_mut().find(|p| p.same_law(&params)) {
            Some(slot) => *slot = params,
            None => self.0.push(params),
        }
    }

    /// The laws given.
    pub fn iter(&self) -> impl Iterator<Item = &FeedbackParams> {
        self.0.iter()
    }

    /// The parameters law `name` runs with on `dip` in a scan at `speed`
    /// Å/s: the ones given, else sqdm-core's default for the scan.
    pub fn resolve(&self, name: &str, dip: Dip, speed: f32) -> Result<FeedbackParams, ParamsError> {
        match self.get(name) {
            Some(p) => Ok(*p),
            None => FeedbackParams::default_for_scan(name, dip, speed)
                .ok_or_else(|| ParamsError::UnknownLaw(name.to_string())),
        }
    }
}

impl Serialize for LawSet {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = serde_json::Map::new();
        for p in &self.0 {
            if let Ok(serde_json::Value::Object(one)) = serde_json::to_value(p) {
                map.extend(one);
            }
        }
        map.serialize(s)
    }
}

impl<'de> Deserialize<'de> for LawSet {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let map = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
        let mut set = LawSet::default();
        for (name, value) in map {
            if value.is_null() {
                // `"tracker": null` (what earlier versions wrote): the default.
                continue;
            }
            let one = serde_json::json!({ name.clone(): value });
            let p: FeedbackParams = serde_json::from_value(one)
                .map_err(|e| serde::de::Error::custom(format!("{name}: {e}")))?;
            set.set(p);
        }
        Ok(set)
    }
}

/// A full parameter set (`--params FILE` reads this as JSON).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamSet {
    /// Negative dip.
    pub neg: LawSet,
    /// Positive dip.
    pub pos: LawSet,
    /// Feedforward moving-mean window, pixels (odd).
    pub feedforward_window: u16,
    /// Which earlier pass the feedforward uses.
    pub feedforward_source: FeedforwardSource,
    /// Lines scanned before the feedforward contributes (procedure step
    /// 5; the loop engages it itself after `2·lines` passes).
    pub feedforward_after_lines: u16,
    /// Output limits.
    pub limits: LimitParams,
}

/// The paper's ESC of `dip` as the paper ran it: Tab. III with the literal
/// gain compensation `G_PLL = 1/(jω+ω_PLL)` ([`GainCompensation::PaperLiteral`],
/// the reading that reproduces the paper's ESC time scales, see README).
pub fn paper_esc(dip: Dip) -> EscParams {
    EscParams {
        compensation: GainCompensation::PaperLiteral,
        ..EscParams::paper(dip)
    }
}

impl ParamSet {
    /// Tab. III as the paper ran it (the core's conventions, see
    /// `sqdm_core::esc`: `k_core = −k_table`; the ESC with
    /// [`paper_esc`]), the tracker at its defaults for the scan, a 5-pixel
    /// mean over the previous pass, feedforward from the second line.
    pub fn paper() -> Self {
        let laws = |dip| {
            LawSet::new([
                FeedbackParams::Esc(paper_esc(dip)),
                FeedbackParams::Stc(StcParams::paper(dip)),
            ])
        };
        Self {
            neg: laws(Dip::Negative),
            pos: laws(Dip::Positive),
            feedforward_window: 5,
            feedforward_source: FeedforwardSource::PreviousPass,
            feedforward_after_lines: 1,
            limits: LimitParams::default(),
        }
    }

    /// The laws of `dip`.
    pub fn dip(&self, dip: Dip) -> &LawSet {
        match dip {
            Dip::Negative => &self.neg,
            Dip::Positive => &self.pos,
        }
    }

    /// The laws of `dip`, to change.
    pub fn dip_mut(&mut self, dip: Dip) -> &mut LawSet {
        match dip {
            Dip::Negative => &mut self.neg,
            Dip::Positive => &mut self.pos,
        }
    }

    /// The feedforward of a line of `pixels` pixels over `length` Å, one
    /// bin per pixel, with this set's window, source and engagement.
    pub fn feedforward(&self, length: f32, pixels: u16) -> FeedforwardParams {
        FeedforwardParams {
            source: self.feedforward_source,
            engage_after_passes: self.feedforward_after_lines.saturating_mul(2),
            ..FeedforwardParams::per_pixel(length, pixels, self.feedforward_window)
        }
    }

    /// The whole controller of law `law` on `dip` for a scan of `pixels`
    /// pixels over `length` Å at `speed` Å/s, sampled every `ts` s.
    pub fn controller(
        &self,
        dip: Dip,
        law: &str,
        ts: f32,
        length: f32,
        pixels: u16,
        speed: f32,
    ) -> Result<ControllerParams, ParamsError> {
        Ok(ControllerParams {
            ts,
            dip,
            feedback: self.dip(dip).resolve(law, dip, speed)?,
            feedforward: self.feedforward(length, pixels),
            limits: self.limits,
        })
    }

    /// Reads a parameter set from a JSON file.
    pub fn from_file(path: &Path) -> Result<Self, ParamsError> {
        let text = std::fs::read_to_string(path).map_err(|e| ParamsError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        serde_json::from_str(&text).map_err(|e| ParamsError::Syntax {
            path: path.display().to_string(),
            line: e.line(),
            column: e.column(),
            message: strip_position(&e.to_string()),
        })
    }
}

/// serde_json's message without its own " at line L column C" (the error
/// states the position once, as `file:line:column`).
fn strip_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn law_sets_read_back_and_default_what_is_not_given() {
        let p = ParamSet::paper();
        let text = serde_json::to_string(&p).unwrap();
        let back: ParamSet = serde_json::from_str(&text).unwrap();
        assert_eq!(back, p);
        // The tracker is not given: sqdm-core's default for the scan.
        let t = p.neg.resolve("tracker", Dip::Negative, 33.3).unwrap();
        assert_eq!(
            Some(t),
            FeedbackParams::default_for_scan("tracker", Dip::Negative, 33.3)
        );
        assert!(matches!(
            p.neg.resolve("pid", Dip::Negative, 33.3),
            Err(ParamsError::UnknownLaw(_))
        ));
        // Earlier files wrote `"tracker": null` for the default.
        let old = text.replacen("\"neg\":{", "\"neg\":{\"tracker\":null,", 1);
        let back: ParamSet = serde_json::from_str(&old).unwrap();
        assert_eq!(back, p);
        // An unknown law is an error naming it.
        let bad = text.replacen("\"neg\":{", "\"neg\":{\"pid\":{},", 1);
        let e = serde_json::from_str::<ParamSet>(&bad).unwrap_err();
        assert!(e.to_string().contains("pid"), "{e}");
    }

    #[test]
    fn the_feedforward_engages_after_the_set_lines() {
        let mut p = ParamSet::paper();
        p.feedforward_after_lines = 3;
        let ff = p.feedforward(600.0, 200);
        assert_eq!((ff.bins, ff.window, ff.engage_after_passes), (200, 5, 6));
    }
}
