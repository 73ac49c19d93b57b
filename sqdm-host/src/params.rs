//! Parameter sets: the controller parameters of both dips for every law,
//! as `sqdm simulate --params FILE` reads them, `sqdm tune` derives them
//! and the emulated board starts from them. Shared by the simulator, the
//! tuner, the board link and the console (none of them keeps its own).
//!
//! The laws are sqdm-core's [`FeedbackParams`]; a set holds, per dip, the
//! parameters of the laws given explicitly ([`LawSet`], a JSON object keyed
//! by law name). A law that is not given takes sqdm-core's default at the
//! scan's sample period ([`FeedbackParams::default_for`]: Tab. III for ESC
//! and STC, the tracker with its adaptive bandwidth).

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

    /// The parameters law `name` runs with on `dip` at sample period `ts`
    /// (s): the ones given, else sqdm-core's default.
    pub fn resolve(&self, name: &str, dip: Dip, ts: f32) -> Result<FeedbackParams, ParamsError> {
        match self.get(name) {
            Some(p) => Ok(*p),
            None => FeedbackParams::default_for(name, dip, ts)
                .ok_or_else(|| ParamsError::UnknownLaw(name.to_string())),
        }
    }
}

impl Serialize for LawSet {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        // Through text, so every f32 is its shortest decimal (crate::json).
        let mut map = serde_json::Map::new();
        for p in &self.0 {
            if let serde_json::Value::Object(one) = crate::json::value(p) {
                map.extend(one);
            }
        }
        map.serialize(s)
    }
}

/// The value of one entry `"name": {…}` of a law map: `null` (what
/// earlier versions wrote for "the default") or the law's parameters,
/// read by [`FeedbackParams`]' own deserializer straight from the file's
/// (so errors keep their position and unknown fields are refused where
/// they are).
struct LawValue(String);

impl<'de> serde::de::DeserializeSeed<'de> for LawValue {
    type Value = Option<FeedbackParams>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_option(self)
    }
}

impl<'de> serde::de::Visitor<'de> for LawValue {
    type Value = Option<FeedbackParams>;
    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "the parameters of {} or null", self.0)
    }
    fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        FeedbackParams::deserialize(Variant {
            name: self.0,
            body: d,
        })
        .map(Some)
    }
}

/// An enum variant `name` whose body is the deserializer `body`.
struct Variant<D> {
    name: String,
    body: D,
}

impl<'de, D: Deserializer<'de>> Deserializer<'de> for Variant<D> {
    type Error = D::Error;
    fn deserialize_any<V: serde::de::Visitor<'de>>(self, v: V) -> Result<V::Value, D::Error> {
        v.visit_enum(self)
    }
    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf option unit unit_struct newtype_struct seq tuple
        tuple_struct map struct enum identifier ignored_any
    }
}

impl<'de, D: Deserializer<'de>> serde::de::EnumAccess<'de> for Variant<D> {
    type Error = D::Error;
    type Variant = Body<D>;
    fn variant_seed<V: serde::de::DeserializeSeed<'de>>(
        self,
        seed: V,
    ) -> Result<(V::Value, Body<D>), D::Error> {
        let tag = seed.deserialize(serde::de::value::StringDeserializer::<D::Error>::new(
            self.name,
        ))?;
        Ok((tag, Body(self.body)))
    }
}

/// The body of a [`Variant`].
struct Body<D>(D);

impl<'de, D: Deserializer<'de>> serde::de::VariantAccess<'de> for Body<D> {
    type Error = D::Error;
    fn unit_variant(self) -> Result<(), D::Error> {
        serde::de::IgnoredAny::deserialize(self.0).map(|_| ())
    }
    fn newtype_variant_seed<T: serde::de::DeserializeSeed<'de>>(
        self,
        seed: T,
    ) -> Result<T::Value, D::Error> {
        seed.deserialize(self.0)
    }
    fn tuple_variant<V: serde::de::Visitor<'de>>(
        self,
        len: usize,
        v: V,
    ) -> Result<V::Value, D::Error> {
        self.0.deserialize_tuple(len, v)
    }
    fn struct_variant<V: serde::de::Visitor<'de>>(
        self,
        fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, D::Error> {
        self.0.deserialize_struct("", fields, v)
    }
}

struct LawSetVisitor;

impl<'de> serde::de::Visitor<'de> for LawSetVisitor {
    type Value = LawSet;
    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "a map of feedback laws ({})",
            FeedbackParams::NAMES.join(", ")
        )
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<LawSet, A::Error> {
        let mut set = LawSet::default();
        while let Some(name) = map.next_key::<String>()? {
            if !FeedbackParams::NAMES.contains(&name.as_str()) {
                return Err(serde::de::Error::custom(format!(
                    "unknown feedback law {name:?} (known: {})",
                    FeedbackParams::NAMES.join(", ")
                )));
            }
            if let Some(p) = map.next_value_seed(LawValue(name))? {
                set.set(p);
            }
        }
        Ok(set)
    }
}

impl<'de> Deserialize<'de> for LawSet {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_map(LawSetVisitor)
    }
}

/// `feedforward_turn_bins`: a whole number of bins, 0 … 65535, with the
/// range in the message (serde's own says "expected u16").
fn turn_bins<'de, D: Deserializer<'de>>(d: D) -> Result<u16, D::Error> {
    struct Bins;
    impl serde::de::Visitor<'_> for Bins {
        type Value = u16;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number of bins per sample, 0 … 65535 (0: the whole turn at once)")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u16, E> {
            u16::try_from(v).map_err(|_| {
                E::custom(format!(
                    "feedforward_turn_bins = {v}: must lie in 0 … 65535 bins per sample"
                ))
            })
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u16, E> {
            u64::try_from(v).map_or_else(
                |_| {
                    Err(E::custom(format!(
                        "feedforward_turn_bins = {v}: must lie in 0 … 65535 bins per sample"
                    )))
                },
                |v| self.visit_u64(v),
            )
        }
    }
    d.deserialize_u64(Bins)
}

/// `feedforward_source`: one of [`FEEDFORWARD_SOURCES`]' names, or `null`
/// (as leaving it out: each law's own), with the names in the message for
/// anything else (serde's own says "expected value" for a number).
fn source_name<'de, D: Deserializer<'de>>(d: D) -> Result<Option<FeedforwardSource>, D::Error> {
    struct Name;
    impl serde::de::Visitor<'_> for Name {
        type Value = Option<FeedforwardSource>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            let names: Vec<&str> = FEEDFORWARD_SOURCES.iter().map(|(n, _)| *n).collect();
            write!(
                f,
                "one of {} (or no feedforward_source: each law's own)",
                names.join(", ")
            )
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Self::Value, E> {
            feedforward_source_named(v)
                .map(Some)
                .ok_or_else(|| E::invalid_value(serde::de::Unexpected::Str(v), &self))
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
    }
    d.deserialize_any(Name)
}

/// A full parameter set (`--params FILE` reads this as JSON; an unknown
/// key anywhere is an error naming its position).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamSet {
    /// Negative dip.
    pub neg: LawSet,
    /// Positive dip.
    pub pos: LawSet,
    /// Feedforward moving-mean window, pixels (odd).
    pub feedforward_window: u16,
    /// Which earlier pass the feedforward uses; absent (`None`): each
    /// law's own ([`FeedbackParams::default_feedforward_source`]: the
    /// predictor for the tracker, the previous pass for ESC and STC).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "source_name"
    )]
    pub feedforward_source: Option<FeedforwardSource>,
    /// Lines scanned before the feedforward contributes (procedure step
    /// 5; the loop engages it itself after `2·lines` passes).
    pub feedforward_after_lines: u16,
    /// Bins of a finished pass the feedforward's turn processes per
    /// sample (sqdm-core's `FeedforwardParams::turn_bins_per_sample`; 0,
    /// the default: all in the sample the pass ends). What an ARMv6-M
    /// board with `Fx` sets so that its turn fits in one sample period;
    /// give it here to simulate that board.
    #[serde(default, deserialize_with = "turn_bins")]
    pub feedforward_turn_bins: u16,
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
    /// mean, each law's own feedforward source (the paper's previous pass
    /// for ESC and STC, the predictor for the tracker), feedforward from
    /// the second line.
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
            feedforward_source: None,
            feedforward_after_lines: 1,
            feedforward_turn_bins: 0,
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

    /// The feedforward source `feedback` runs with: the one given, else
    /// the law's own.
    pub fn feedforward_source_for(&self, feedback: &FeedbackParams) -> FeedforwardSource {
        self.feedforward_source
            .unwrap_or(feedback.default_feedforward_source())
    }

    /// The feedforward of law `feedback` on a line of `pixels` pixels over
    /// `length` Å, one bin per pixel, with this set's window, source (see
    /// [`Self::feedforward_source_for`]) and engagement.
    pub fn feedforward(
        &self,
        feedback: &FeedbackParams,
        length: f32,
        pixels: u16,
    ) -> FeedforwardParams {
        FeedforwardParams {
            source: self.feedforward_source_for(feedback),
            engage_after_passes: self.feedforward_after_lines.saturating_mul(2),
            turn_bins_per_sample: self.feedforward_turn_bins,
            ..FeedforwardParams::per_pixel(length, pixels, self.feedforward_window)
        }
    }

    /// The whole controller of law `law` on `dip` for a scan of `pixels`
    /// pixels over `length` Å, sampled every `ts` s.
    pub fn controller(
        &self,
        dip: Dip,
        law: &str,
        ts: f32,
        length: f32,
        pixels: u16,
    ) -> Result<ControllerParams, ParamsError> {
        let feedback = self.dip(dip).resolve(law, dip, ts)?;
        let feedforward = self.feedforward(&feedback, length, pixels);
        Ok(ControllerParams {
            ts,
            dip,
            feedback,
            feedforward,
            limits: self.limits,
        })
    }

    /// Reads a parameter set from a JSON file: a set as `sqdm tune
    /// --write-params` writes it, or the whole document `sqdm tune --json`
    /// prints (its `params` object is the set). Unknown keys are errors
    /// with their `file:line:column`.
    pub fn from_file(path: &Path) -> Result<Self, ParamsError> {
        let text = std::fs::read_to_string(path).map_err(|e| ParamsError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_json(path, &text)
    }

    /// [`Self::from_file`] on the text of `path`.
    pub fn from_json(path: &Path, text: &str) -> Result<Self, ParamsError> {
        let syntax = |e: serde_json::Error| ParamsError::Syntax {
            path: path.display().to_string(),
            line: e.line(),
            column: e.column(),
            message: strip_position(&e.to_string()),
        };
        // `sqdm tune --json` output has `fit` and `params` at the top.
        let shape: serde_json::Value = serde_json::from_str(text).map_err(syntax)?;
        let tune_doc = shape.get("fit").is_some() && shape.get("params").is_some();
        if tune_doc {
            serde_json::from_str::<TuneDocument>(text)
                .map(|d| d.params)
                .map_err(syntax)
        } else {
            serde_json::from_str(text).map_err(syntax)
        }
    }
}

/// The document `sqdm tune --json` prints: the set is its `params`; the
/// other members are what the set was derived from.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TuneDocument {
    params: ParamSet,
    #[serde(rename = "fit")]
    _fit: serde::de::IgnoredAny,
    #[serde(rename = "derived", default)]
    _derived: Option<serde::de::IgnoredAny>,
    #[serde(rename = "params_source", default)]
    _params_source: Option<serde::de::IgnoredAny>,
    #[serde(rename = "sweep", default)]
    _sweep: Option<serde::de::IgnoredAny>,
}

/// serde_json's message without its own " at line L column C" (the error
/// states the position once, as `file:line:column`).
fn strip_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message.to_string(),
    }
}

/// The feedforward sources by the names a parameter file gives them
/// (`feedforward_source`; sqdm-core's serde names): the one table the
/// command line and the console read them from.
pub const FEEDFORWARD_SOURCES: [(&str, FeedforwardSource); 4] = [
    ("previous_pass", FeedforwardSource::PreviousPass),
    ("same_direction", FeedforwardSource::SameDirection),
    ("both_passes", FeedforwardSource::BothPasses),
    ("predicted", FeedforwardSource::Predicted),
];

/// The source called `name` in [`FEEDFORWARD_SOURCES`].
pub fn feedforward_source_named(name: &str) -> Option<FeedforwardSource> {
    FEEDFORWARD_SOURCES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|&(_, source)| source)
}

/// The name of `source` in [`FEEDFORWARD_SOURCES`].
pub fn feedforward_source_name(source: FeedforwardSource) -> &'static str {
    FEEDFORWARD_SOURCES
        .iter()
        .find(|(_, s)| *s == source)
        .map_or("?", |(name, _)| name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_feedforward_source_names_are_the_parameter_files() {
        for (name, source) in FEEDFORWARD_SOURCES {
            assert_eq!(serde_json::to_value(source).unwrap(), name);
            assert_eq!(feedforward_source_name(source), name);
            // Every variant is in the table (a new one fails to compile here).
            match source {
                FeedforwardSource::PreviousPass
                | FeedforwardSource::SameDirection
                | FeedforwardSource::BothPasses
                | FeedforwardSource::Predicted => {}
            }
        }
        let distinct: std::collections::HashSet<_> =
            FEEDFORWARD_SOURCES.iter().map(|(_, s)| *s as u8).collect();
        assert_eq!(distinct.len(), FEEDFORWARD_SOURCES.len());
    }

    #[test]
    fn law_sets_read_back_and_default_what_is_not_given() {
        let p = ParamSet::paper();
        let text = serde_json::to_string(&p).unwrap();
        let back: ParamSet = serde_json::from_str(&text).unwrap();
        assert_eq!(back, p);
        // The tracker is not given: sqdm-core's default for the scan.
        let t = p.neg.resolve("tracker", Dip::Negative, 5e-3).unwrap();
        assert_eq!(
            t,
            FeedbackParams::Tracker(sqdm_core::TrackerParams::adaptive(Dip::Negative, 5e-3))
        );
        assert!(matches!(
            p.neg.resolve("pid", Dip::Negative, 5e-3),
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
    fn unknown_keys_are_refused_where_they_are() {
        let text = serde_json::to_string_pretty(&ParamSet::paper()).unwrap();
        let f = Path::new("p.json");
        // A misspelled key inside a law: its own line and column.
        let bad = text.replacen("\"dither_amplitude\"", "\"dither_amplitud\"", 1);
        let line = bad
            .lines()
            .position(|l| l.contains("dither_amplitud"))
            .unwrap()
            + 1;
        let e = ParamSet::from_json(f, &bad).unwrap_err().to_string();
        assert!(e.starts_with(&format!("p.json:{line}:")), "{e}");
        assert!(e.contains("unknown field `dither_amplitud`"), "{e}");
        assert_eq!(e.matches("line").count(), 0, "{e}");
        // At the top level.
        let bad = text.replacen("\"limits\"", "\"limit\"", 1);
        let e = ParamSet::from_json(f, &bad).unwrap_err().to_string();
        assert!(e.contains("unknown field `limit`"), "{e}");
        // Inside the limits.
        let bad = text.replacen("\"slew_rate\"", "\"slew\"", 1);
        let e = ParamSet::from_json(f, &bad).unwrap_err().to_string();
        assert!(e.contains("unknown field `slew`"), "{e}");
    }

    #[test]
    fn shortest_f32_decimals_are_written() {
        let text = serde_json::to_string(&ParamSet::paper()).unwrap();
        // Tab. III's a_d = 1 mV as 0.001, not 0.0010000000474974513.
        assert!(
            text.contains(":0.001,") || text.contains(":0.001}"),
            "{text}"
        );
        assert!(!text.contains("0000000"), "{text}");
    }

    #[test]
    fn the_feedforward_engages_after_the_set_lines() {
        let mut p = ParamSet::paper();
        p.feedforward_after_lines = 3;
        let tracker = p
            .dip(Dip::Negative)
            .resolve("tracker", Dip::Negative, 5e-3)
            .unwrap();
        let ff = p.feedforward(&tracker, 600.0, 200);
        assert_eq!((ff.bins, ff.window, ff.engage_after_passes), (200, 5, 6));
    }

    /// No source given: the tracker, which tells its lag-free on-point
    /// bias, predicts; ESC and STC, which do not, take the previous pass.
    /// A source given (set, or in a file) is every law's.
    #[test]
    fn each_law_takes_its_own_feedforward_source_unless_one_is_given() {
        let source = |p: &ParamSet, law: &str| {
            p.controller(Dip::Positive, law, 5e-3, 600.0, 200)
                .unwrap()
                .feedforward
                .source
        };
        let mut p = ParamSet::paper();
        assert_eq!(source(&p, "tracker"), FeedforwardSource::Predicted);
        assert_eq!(source(&p, "esc"), FeedforwardSource::PreviousPass);
        assert_eq!(source(&p, "stc"), FeedforwardSource::PreviousPass);
        p.feedforward_source = Some(FeedforwardSource::SameDirection);
        for law in ["tracker", "esc", "stc"] {
            assert_eq!(source(&p, law), FeedforwardSource::SameDirection, "{law}");
        }
        // A file: absent is each law's own (and is how the paper set is
        // written), present is the one given.
        let f = Path::new("p.json");
        let text = serde_json::to_string(&ParamSet::paper()).unwrap();
        assert!(!text.contains("feedforward_source"), "{text}");
        assert_eq!(
            ParamSet::from_json(f, &text).unwrap().feedforward_source,
            None
        );
        let given = text.replacen('{', "{\"feedforward_source\":\"previous_pass\",", 1);
        let read = ParamSet::from_json(f, &given).unwrap();
        assert_eq!(source(&read, "tracker"), FeedforwardSource::PreviousPass);
        // `null` is as leaving it out.
        let null = text.replacen('{', "{\"feedforward_source\":null,", 1);
        assert_eq!(
            ParamSet::from_json(f, &null).unwrap().feedforward_source,
            None
        );
    }
}
