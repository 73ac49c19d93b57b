//! Processor in the loop: the board's front end when the microscope is on
//! the other side of the link.
//!
//! The host runs the plant and the scan; each sample instant it sends what
//! the converters would have read ([`PilSample`]: Δf, x, y and read
//! failures), the board runs one [`Core::tick`](super::Core::tick) of its
//! loop on a [`PilFrontEnd`] holding that sample, and answers the bias its
//! loop wrote ([`PilBias`](super::PilBias)). The host applies it to the plant from the next
//! sample instant on, so the one-sample loop delay of a real board (a
//! bias written at tick n is first seen by the read at tick n + 1) is kept
//! exactly, and the loop runs in lockstep with the host instead of a timer.

use super::messages::PilSample;
use crate::frontend::{
    BiasError, BiasOutput, BiasRange, DeltaFInput, Position, PositionInput, RangeEnd, ReadError,
    Signal,
};

impl PilSample {
    /// What the converters of `front_end` read at this sample instant, as
    /// the host sends it for sample `tick`: the values, or the failure of
    /// each read in `flags` (the inverse of [`PilFrontEnd`]).
    pub fn read<F: DeltaFInput + PositionInput>(front_end: &mut F, tick: u32) -> Self {
        let mut flags = 0;
        let delta_f = match front_end.read_delta_f() {
            Ok(v) => v,
            Err(ReadError::Saturated { clipped, .. }) => {
                flags |= Self::DELTA_F_SATURATED;
                clipped
            }
            Err(ReadError::Converter(_)) => {
                flags |= Self::DELTA_F_FAILED;
                f32::NAN
            }
        };
        let (x, y) = match front_end.read_position() {
            Ok(p) => (p.x_angstrom, p.y_angstrom),
            Err(ReadError::Saturated { clipped, .. }) => {
                flags |= Self::POSITION_SATURATED;
                (clipped, f32::NAN)
            }
            Err(ReadError::Converter(_)) => {
                flags |= Self::POSITION_FAILED;
                (f32::NAN, f32::NAN)
            }
        };
        Self {
            tick,
            delta_f,
            x,
            y,
            flags,
        }
    }
}

/// The error of a read the host reported as failed
/// ([`PilSample::DELTA_F_FAILED`], [`PilSample::POSITION_FAILED`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct HostReadError;

/// A front end over one received [`PilSample`]: the reads return the
/// sample (or the failure it reports), a bias write is checked against the
/// board's safe window and kept for the answer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PilFrontEnd {
    sample: PilSample,
    window: BiasRange,
    written: Option<f32>,
}

impl PilFrontEnd {
    /// A front end for one tick on `sample`, refusing biases outside
    /// `window`.
    pub fn new(sample: PilSample, window: BiasRange) -> Self {
        Self {
            sample,
            window,
            written: None,
        }
    }

    /// The last bias written during the tick, V.
    pub fn written(&self) -> Option<f32> {
        self.written
    }

    fn read<T>(
        &self,
        failed: u8,
        saturated: u8,
        signal: Signal,
        clipped: f32,
        value: T,
    ) -> Result<T, ReadError<HostReadError>> {
        let flags = self.sample.flags;
        if flags & failed != 0 {
            Err(ReadError::Converter(HostReadError))
        } else if flags & saturated != 0 {
            Err(ReadError::Saturated {
                signal,
                end: if clipped < 0.0 {
                    RangeEnd::Low
                } else {
                    RangeEnd::High
                },
                clipped,
            })
        } else {
            Ok(value)
        }
    }
}

impl DeltaFInput for PilFrontEnd {
    type Error = HostReadError;

    fn read_delta_f(&mut self) -> Result<f32, ReadError<HostReadError>> {
        let df = self.sample.delta_f;
        self.read(
            PilSample::DELTA_F_FAILED,
            PilSample::DELTA_F_SATURATED,
            Signal::DeltaF,
            df,
            df,
        )
    }
}

impl PositionInput for PilFrontEnd {
    type Error = HostReadError;

    fn read_position(&mut self) -> Result<Position, ReadError<HostReadError>> {
        let p = Position {
            x_angstrom: self.sample.x,
            y_angstrom: self.sample.y,
        };
        self.read(
            PilSample::POSITION_FAILED,
            PilSample::POSITION_SATURATED,
            Signal::X,
            p.x_angstrom,
            p,
        )
    }
}

impl BiasOutput for PilFrontEnd {
    type Error = HostReadError;

    /// Checks the request against the window; the host's DAC model
    /// quantises it.
    fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<HostReadError>> {
        let v = self.window.check(volts)?;
        self.written = Some(v);
        Ok(v)
    }

    fn bias_range(&self) -> BiasRange {
        self.window
    }
}
