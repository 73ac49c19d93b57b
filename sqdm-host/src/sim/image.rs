//! From per-pass maps of Vb to the image of a dip: the one rule every tool
//! (the simulator, `sqdm potential` on a board's recording, `sqdm pil`)
//! applies.
//!
//! * The passes the law is imaged from ([`crate::laws::image_passes`]):
//!   the forward map, or the mean of both passes.
//! * What the law's bias stands for (its [`OperatingPoint`] at the first
//!   pixel): `Vb − offset` is the spectrum minimum (ESC: offset 0, STC:
//!   e_STC), or the dip parameter V∓, whose spectrum minimum on the model
//!   is the image (the tracker).

use serde::{Deserialize, Serialize};
use sqdm_core::{Dip, DipPositions, FeedbackParams, ImageReference, OperatingPoint, Spectrum};

use super::scan::PassMaps;
use super::SimError;
use crate::io::Map2;
use crate::laws::{image_passes, ImagePasses};

/// What the `sqdm` tracker's image is made of.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ImageSource {
    /// The bias Vb (minus the operating offset).
    #[default]
    Bias,
    /// The tracker's model-based dip estimate (laws without one image Vb).
    Estimate,
}

impl ImageSource {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 2] = ["bias", "estimate"];
}

impl std::str::FromStr for ImageSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "bias" => Ok(Self::Bias),
            "estimate" => Ok(Self::Estimate),
            _ => Err(format!("{s:?}: use bias or estimate")),
        }
    }
}

/// Everything the rule needs to know about a recorded dip map: the law
/// that ran, where it started, the model it was built on. `sqdm
/// potential` reads it from a recording's `params.json`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageBasis {
    /// The dip.
    pub dip: Dip,
    /// The law and its parameters.
    pub feedback: FeedbackParams,
    /// Where it started and what its bias stands for.
    pub operating_point: OperatingPoint,
    /// The spectrum model the law was built on.
    pub model: sqdm_core::SpectrumModel,
}

/// The image of a dip and the same of its backward passes alone (for the
/// report), V.
pub fn dip_image(
    maps: &PassMaps,
    estimate: Option<&PassMaps>,
    basis: &ImageBasis,
    source: ImageSource,
) -> Result<(Map2, Map2), SimError> {
    let model = Spectrum::new(basis.model.spectrum)?;
    let start = basis.model.dips;
    let passes = image_passes(&basis.feedback);
    let (maps, reference) = match (basis.operating_point.image, source, estimate) {
        // The estimate is the dip parameter already.
        (ImageReference::DipParameter { .. }, ImageSource::Estimate, Some(e)) => {
            (e, ImageReference::DipParameter { offset: 0.0 })
        }
        (r, _, _) => (maps, r),
    };
    let combined = match passes {
        ImagePasses::Forward => maps.forward.clone(),
        ImagePasses::Both => maps
            .forward
            .zip_with(&maps.backward, |f, b| 0.5 * (f + b))
            .map_err(|e| SimError::Invalid(e.to_string()))?,
    };
    let convert = |m: &Map2| -> Map2 {
        match reference {
            ImageReference::Minimum { offset } => m.map_values(|v| v - f64::from(offset)),
            ImageReference::DipParameter { offset } => {
                // Newton warm-started from the previous pixel's offset (two
                // iterations instead of six; the maps are smooth along a
                // line).
                let guess = std::cell::Cell::new(0.0);
                m.map_values(|v| {
                    let mut d: DipPositions = start;
                    let v = v - f64::from(offset);
                    match basis.dip {
                        Dip::Negative => d.v_neg = v as f32,
                        Dip::Positive => d.v_pos = v as f32,
                    }
                    match model.dip_minimum_from(basis.dip, d, guess.get()) {
                        Ok(min) => {
                            guess.set(min - f64::from(d.get(basis.dip)));
                            min
                        }
                        Err(_) => f64::NAN,
                    }
                })
            }
        }
    };
    Ok((convert(&combined), convert(&maps.backward)))
}
