//! Texas Instruments ADS8688: 16-bit, 500 kSPS, 8-channel SAR ADC with
//! programmable bipolar/unipolar input ranges.
//!
//! # Bus
//!
//! * SPI **mode 1** (CPOL = 0, CPHA = 1): the ADS8688 latches SDI on the
//!   falling edge of SCLK and launches SDO on the rising edge; SCLK up to
//!   17 MHz. `CS` is the chip select of the [`SpiDevice`]; the chip samples
//!   the selected input at the falling edge of `CS`, so each frame is its own
//!   transaction.
//! * Command frames are 32 bits: the 16-bit command on SDI in bits 31..16,
//!   and on SDO in bits 15..0 the conversion result of the sample taken at
//!   this frame's `CS` falling edge, straight binary (0x0000 = lowest
//!   voltage of the range, 0x8000 = 0 V on bipolar ranges).
//! * Program-register frames are 24 bits: `(addr << 9) | (W << 8) | data` on
//!   SDI, then 8 clocks during which SDO returns the register contents.
//!
//! # The pipeline
//!
//! A `MAN_Ch_n` command selects the channel sampled at the **next** frame's
//! `CS` falling edge, so the data in frame *k* belongs to the channel selected
//! in frame *k − 1*. The driver remembers what is selected and exposes only
//! sequenced reads ([`Ads8688::read_channels`]) that return each result tagged
//! with its channel and range, so results cannot be attributed to the wrong
//! channel. Any non-conversion frame (reset, standby, register access) makes
//! the selection unknown; the next read then spends one priming frame.
//!
//! Only manual channel selection is used; auto-sequence mode (`AUTO_RST`) and
//! the AUX input are not.

use embedded_hal::spi::SpiDevice;

use crate::frontend::{
    CalibrationError, CalibrationField, Code, CodeScale, DeltaFCalibration, DeltaFInput, Position,
    PositionCalibration, PositionInput, ReadError, Saturated, Signal,
};

/// A 16-bit ADS8688 conversion result (straight binary).
pub type Ads8688Code = Code<16>;

/// The ADS8688's internal reference voltage, V.
pub const INTERNAL_REFERENCE_V: f32 = 4.096;

/// Command words (SDI bits 31..16 of a 32-bit frame).
pub mod command {
    use super::Channel;

    /// Continue in the current mode (manual: sample the same channel again).
    pub const NO_OP: u16 = 0x0000;
    /// Enter standby.
    pub const STDBY: u16 = 0x8200;
    /// Power down.
    pub const PWR_DN: u16 = 0x8300;
    /// Reset all program registers to their defaults.
    pub const RST: u16 = 0x8500;
    /// Auto-sequence mode with reset (not used by this driver).
    pub const AUTO_RST: u16 = 0xA000;

    /// `MAN_Ch_n = 0xC000 | (n << 10)`: select channel n for the next frame
    /// (Ch0 0xC000, Ch1 0xC400, …, Ch7 0xDC00).
    pub const fn manual_channel(channel: Channel) -> u16 {
        0xC000 | (channel as u16) << 10
    }
}

/// Address of the channel-0 input-range register; channel n is at `0x05 + n`.
pub const RANGE_REGISTER_BASE: u8 = 0x05;

/// One of the eight analog inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[repr(u8)]
pub enum Channel {
    /// AIN0.
    Ch0 = 0,
    /// AIN1.
    Ch1 = 1,
    /// AIN2.
    Ch2 = 2,
    /// AIN3.
    Ch3 = 3,
    /// AIN4.
    Ch4 = 4,
    /// AIN5.
    Ch5 = 5,
    /// AIN6.
    Ch6 = 6,
    /// AIN7.
    Ch7 = 7,
}

impl Channel {
    /// All channels in order.
    pub const ALL: [Self; 8] = [
        Self::Ch0,
        Self::Ch1,
        Self::Ch2,
        Self::Ch3,
        Self::Ch4,
        Self::Ch5,
        Self::Ch6,
        Self::Ch7,
    ];

    /// 0..=7.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The channel with this index, or `None` past 7.
    pub fn from_index(index: usize) -> Option<Self> {
        Self::ALL.get(index).copied()
    }

    /// Address of this channel's input-range register (0x05..=0x0C).
    pub const fn range_register(self) -> u8 {
        RANGE_REGISTER_BASE + self as u8
    }
}

/// Input range of one channel (range-select register value), in multiples of
/// the reference; the volts given are for the internal 4.096 V reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[repr(u8)]
pub enum InputRange {
    /// ±2.5 · Vref (±10.24 V), 0x00, the reset default.
    PlusMinus2_5Vref = 0x00,
    /// ±1.25 · Vref (±5.12 V), 0x01.
    PlusMinus1_25Vref = 0x01,
    /// ±0.625 · Vref (±2.56 V), 0x02.
    PlusMinus0_625Vref = 0x02,
    /// 0 to 2.5 · Vref (0–10.24 V), 0x05.
    ZeroTo2_5Vref = 0x05,
    /// 0 to 1.25 · Vref (0–5.12 V), 0x06.
    ZeroTo1_25Vref = 0x06,
}

impl InputRange {
    /// The range-select register value.
    pub const fn register_value(self) -> u8 {
        self as u8
    }

    /// The range for a register value, or `None` for values this driver does
    /// not support.
    pub fn from_register_value(value: u8) -> Option<Self> {
        [
            Self::PlusMinus2_5Vref,
            Self::PlusMinus1_25Vref,
            Self::PlusMinus0_625Vref,
            Self::ZeroTo2_5Vref,
            Self::ZeroTo1_25Vref,
        ]
        .into_iter()
        .find(|range| range.register_value() == value)
    }

    /// The half-open span `[low, high)`, V, for reference `vref_v`.
    pub fn span_volts(self, vref_v: f32) -> (f32, f32) {
        match self {
            Self::PlusMinus2_5Vref => (-2.5 * vref_v, 2.5 * vref_v),
            Self::PlusMinus1_25Vref => (-1.25 * vref_v, 1.25 * vref_v),
            Self::PlusMinus0_625Vref => (-0.625 * vref_v, 0.625 * vref_v),
            Self::ZeroTo2_5Vref => (0.0, 2.5 * vref_v),
            Self::ZeroTo1_25Vref => (0.0, 1.25 * vref_v),
        }
    }
}

/// Board configuration: reference voltage and one range per channel.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Ads8688Config {
    reference_v: f32,
    ranges: [InputRange; 8],
    /// Precomputed from `reference_v` and `ranges`, indexed by channel.
    scales: [CodeScale<16>; 8],
}

impl Ads8688Config {
    /// Configuration for reference `reference_v` (V; 4.096 internal) and the
    /// given per-channel ranges (index = channel). Errors: `NotFinite` or
    /// `NotPositive` naming `ReferenceVolts`.
    pub fn new(reference_v: f32, ranges: [InputRange; 8]) -> Result<Self, CalibrationError> {
        if !reference_v.is_finite() {
            return Err(CalibrationError::NotFinite(
                CalibrationField::ReferenceVolts,
            ));
        }
        if reference_v <= 0.0 {
            return Err(CalibrationError::NotPositive(
                CalibrationField::ReferenceVolts,
            ));
        }
        // Start from the reset-default range, then overwrite every entry.
        let mut scales = [CodeScale::bipolar(2.5 * reference_v)?; 8];
        for (scale, range) in scales.iter_mut().zip(ranges) {
            let (low, high) = range.span_volts(reference_v);
            *scale = CodeScale::from_half_open_span(low, high)?;
        }
        Ok(Self {
            reference_v,
            ranges,
            scales,
        })
    }

    /// [`Ads8688Config::new`] with the internal 4.096 V reference.
    pub fn with_internal_reference(ranges: [InputRange; 8]) -> Result<Self, CalibrationError> {
        Self::new(INTERNAL_REFERENCE_V, ranges)
    }

    /// Reference voltage, V.
    pub fn reference_v(&self) -> f32 {
        self.reference_v
    }

    /// Range of `channel`.
    #[allow(clippy::indexing_slicing)] // index() ≤ 7, one entry per channel
    pub fn range(&self, channel: Channel) -> InputRange {
        self.ranges[channel.index()]
    }

    /// Transfer function of `channel`.
    #[allow(clippy::indexing_slicing)] // index() ≤ 7, one entry per channel
    pub fn scale(&self, channel: Channel) -> &CodeScale<16> {
        &self.scales[channel.index()]
    }
}

/// One conversion result, tagged with the channel it belongs to and the
/// scale of that channel's range.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ChannelSample {
    channel: Channel,
    code: Ads8688Code,
    scale: CodeScale<16>,
}

impl ChannelSample {
    /// The channel that was sampled.
    pub fn channel(&self) -> Channel {
        self.channel
    }

    /// The raw conversion result.
    pub fn code(&self) -> Ads8688Code {
        self.code
    }

    /// The input voltage, V, or [`Saturated`] for an end code (the input
    /// may be beyond the range).
    pub fn volts(&self) -> Result<f32, Saturated<f32>> {
        self.scale.to_volts_checked(self.code)
    }
}

/// ADS8688 driver error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Error<E> {
    /// The SPI transaction failed. The channel selection is then unknown
    /// and the next read primes again.
    Spi(E),
    /// [`Ads8688::verify_ranges`] read back a different range register value.
    RangeMismatch {
        /// The channel whose register differs.
        channel: Channel,
        /// The range configured.
        expected: InputRange,
        /// The register value read back.
        read_back: u8,
    },
}

/// ADS8688 on an [`SpiDevice`] (mode 1, 8-bit words).
#[derive(Debug)]
pub struct Ads8688<SPI> {
    spi: SPI,
    config: Ads8688Config,
    /// The channel the next frame's `CS` falling edge samples, if known.
    selected: Option<Channel>,
}

impl<SPI> Ads8688<SPI> {
    /// Wraps the device; sends nothing. Call [`Ads8688::init`] before use.
    pub const fn new(spi: SPI, config: Ads8688Config) -> Self {
        Self {
            spi,
            config,
            selected: None,
        }
    }

    /// The board configuration.
    pub fn config(&self) -> &Ads8688Config {
        &self.config
    }

    /// The channel the next conversion frame will sample, if known.
    pub fn selected(&self) -> Option<Channel> {
        self.selected
    }

    /// Gives the SPI device back.
    pub fn release(self) -> SPI {
        self.spi
    }
}

impl<SPI: SpiDevice> Ads8688<SPI> {
    /// Resets the program registers and programs every channel's range:
    ///
    /// 1. `85 00 00 00` (`RST`);
    /// 2. per channel n = 0..=7, `AA RR 00` with `AA = ((0x05 + n) << 1) | 1`
    ///    (0x0B, 0x0D, …, 0x19) and `RR` the range value, e.g. Ch0 at
    ///    ±1.25·Vref is `0B 01 00`.
    pub fn init(&mut self) -> Result<(), Error<SPI::Error>> {
        self.send_command(command::RST)?;
        for channel in Channel::ALL {
            let range = self.config.range(channel).register_value();
            self.write_program_register(channel.range_register(), range)?;
        }
        Ok(())
    }

    /// Reads every range register back (`AA 00 00`, `AA = (0x05 + n) << 1`,
    /// value in the third byte of SDO) and compares with the configuration.
    pub fn verify_ranges(&mut self) -> Result<(), Error<SPI::Error>> {
        for channel in Channel::ALL {
            let expected = self.config.range(channel);
            let read_back = self.read_program_register(channel.range_register())?;
            if read_back != expected.register_value() {
                return Err(Error::RangeMismatch {
                    channel,
                    expected,
                    read_back,
                });
            }
        }
        Ok(())
    }

    /// Selects `channel` for the next conversion frame (`MAN_Ch_n`, one
    /// 32-bit frame; the data clocked out meanwhile belongs to the previous
    /// selection and is discarded). Reads do this themselves when needed;
    /// calling it ahead saves the priming frame on the first read.
    pub fn select_channel(&mut self, channel: Channel) -> Result<(), Error<SPI::Error>> {
        self.selected = None;
        self.exchange(command::manual_channel(channel))?;
        self.selected = Some(channel);
        Ok(())
    }

    /// Converts `channels` in order; `result[i]` is `channels[i]`. Leaves
    /// `channels[0]` selected, so calling again with the same list costs
    /// exactly `N` frames. Equivalent to
    /// `read_channels_then_select(channels, channels[0])`.
    ///
    /// Example, `[Ch0, Ch1, Ch2]` with nothing selected yet:
    ///
    /// | frame (SDI)   | data on SDO belongs to         |
    /// |---------------|--------------------------------|
    /// | `C0 00 00 00` | previous selection (discarded) |
    /// | `C4 00 00 00` | Ch0                            |
    /// | `C8 00 00 00` | Ch1                            |
    /// | `C0 00 00 00` | Ch2                            |
    pub fn read_channels<const N: usize>(
        &mut self,
        channels: &[Channel; N],
    ) -> Result<[ChannelSample; N], Error<SPI::Error>> {
        match channels.first() {
            Some(&first) => self.read_channels_then_select(channels, first),
            None => self.read_channels_then_select(channels, Channel::Ch0),
        }
    }

    /// As [`Ads8688::read_channels`], but the last frame selects `next`, so a
    /// following read that starts with `next` needs no priming frame. A
    /// priming `MAN_Ch` frame is sent first only if `channels[0]` is not
    /// already selected. `N = 0` sends nothing.
    pub fn read_channels_then_select<const N: usize>(
        &mut self,
        channels: &[Channel; N],
        next: Channel,
    ) -> Result<[ChannelSample; N], Error<SPI::Error>> {
        let mut codes = [Code::MIN; N];
        if let Some(&first) = channels.first() {
            // Unknown until the whole sequence succeeds.
            let previous = self.selected.take();
            if previous != Some(first) {
                self.exchange(command::manual_channel(first))?;
            }
            for (i, code) in codes.iter_mut().enumerate() {
                let following = channels.get(i + 1).copied().unwrap_or(next);
                *code = self.exchange(command::manual_channel(following))?;
            }
            self.selected = Some(next);
        }
        #[allow(clippy::indexing_slicing)] // i < N: both arrays have N entries
        let samples = core::array::from_fn(|i| {
            let channel = channels[i];
            ChannelSample {
                channel,
                code: codes[i],
                scale: *self.config.scale(channel),
            }
        });
        Ok(samples)
    }

    /// Converts one channel (`read_channels(&[channel])`).
    pub fn read_channel(&mut self, channel: Channel) -> Result<ChannelSample, Error<SPI::Error>> {
        let [sample] = self.read_channels(&[channel])?;
        Ok(sample)
    }

    /// Enters standby: `82 00 00 00`. The next read's priming `MAN_Ch` frame
    /// wakes the device; allow the datasheet's wake-up time before trusting
    /// conversions (this driver has no delay source).
    pub fn standby(&mut self) -> Result<(), Error<SPI::Error>> {
        self.send_command(command::STDBY)
    }

    /// Powers down: `83 00 00 00`. As for [`Ads8688::standby`], with the much
    /// longer power-down wake-up time (of the order of 15 ms; check the
    /// datasheet for your part).
    pub fn power_down(&mut self) -> Result<(), Error<SPI::Error>> {
        self.send_command(command::PWR_DN)
    }

    /// Writes a program register: `AA DD 00` with `AA = (address << 1) | 1`.
    pub fn write_program_register(
        &mut self,
        address: u8,
        value: u8,
    ) -> Result<(), Error<SPI::Error>> {
        self.selected = None;
        let [high, low] = ((u16::from(address) << 9) | (1 << 8) | u16::from(value)).to_be_bytes();
        self.spi.write(&[high, low, 0x00]).map_err(Error::Spi)
    }

    /// Reads a program register: `AA 00 00` with `AA = address << 1`; the
    /// value is clocked out in the last 8 bits of the frame.
    pub fn read_program_register(&mut self, address: u8) -> Result<u8, Error<SPI::Error>> {
        self.selected = None;
        let [high, low] = (u16::from(address) << 9).to_be_bytes();
        let mut frame = [high, low, 0x00];
        self.spi.transfer_in_place(&mut frame).map_err(Error::Spi)?;
        Ok(frame[2])
    }

    /// A command frame whose SDO half is not needed.
    fn send_command(&mut self, command: u16) -> Result<(), Error<SPI::Error>> {
        self.selected = None;
        let [high, low] = command.to_be_bytes();
        self.spi.write(&[high, low, 0x00, 0x00]).map_err(Error::Spi)
    }

    /// One 32-bit command frame; returns SDO bits 15..0.
    fn exchange(&mut self, command: u16) -> Result<Ads8688Code, Error<SPI::Error>> {
        let [high, low] = command.to_be_bytes();
        let mut frame = [high, low, 0x00, 0x00];
        self.spi.transfer_in_place(&mut frame).map_err(Error::Spi)?;
        Ok(Code::from_low_bits(u32::from(u16::from_be_bytes([
            frame[2], frame[3],
        ]))))
    }
}

/// Which ADS8688 inputs carry the three front-end signals.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct InputChannels {
    /// PLL Δf output.
    pub delta_f: Channel,
    /// Scan-generator x monitor.
    pub x: Channel,
    /// Scan-generator y monitor.
    pub y: Channel,
}

/// An ADS8688 reading Δf and x/y: the [`DeltaFInput`] and [`PositionInput`]
/// of the board.
///
/// Reads are chained so that, called in the sample loop's order
/// (`read_delta_f` then `read_position`), each sample costs exactly three
/// frames: Δf's frame selects x, x's selects y, y's selects Δf again.
/// Other call orders stay correct and only spend priming frames.
#[derive(Debug)]
pub struct Ads8688Inputs<SPI> {
    adc: Ads8688<SPI>,
    channels: InputChannels,
    delta_f: DeltaFCalibration,
    position: PositionCalibration,
}

impl<SPI> Ads8688Inputs<SPI> {
    /// Combines an (initialised) ADC with the channel map and calibrations.
    pub const fn new(
        adc: Ads8688<SPI>,
        channels: InputChannels,
        delta_f: DeltaFCalibration,
        position: PositionCalibration,
    ) -> Self {
        Self {
            adc,
            channels,
            delta_f,
            position,
        }
    }

    /// The ADC, e.g. for [`Ads8688::verify_ranges`].
    pub fn adc_mut(&mut self) -> &mut Ads8688<SPI> {
        &mut self.adc
    }

    /// Gives the ADC back.
    pub fn release(self) -> Ads8688<SPI> {
        self.adc
    }
}

/// Converts a sample to the signal's unit, reporting an end code as
/// saturation of `signal`.
fn measured<E>(
    sample: &ChannelSample,
    signal: Signal,
    to_unit: impl Fn(f32) -> f32,
) -> Result<f32, ReadError<Error<E>>> {
    sample
        .volts()
        .map(&to_unit)
        .map_err(|saturated| ReadError::Saturated {
            signal,
            end: saturated.end,
            clipped: to_unit(saturated.nearest),
        })
}

impl<SPI: SpiDevice> DeltaFInput for Ads8688Inputs<SPI> {
    type Error = Error<SPI::Error>;

    fn read_delta_f(&mut self) -> Result<f32, ReadError<Self::Error>> {
        let InputChannels { delta_f, x, .. } = self.channels;
        let [sample] = self
            .adc
            .read_channels_then_select(&[delta_f], x)
            .map_err(ReadError::Converter)?;
        measured(&sample, Signal::DeltaF, |v| self.delta_f.hz(v))
    }
}

impl<SPI: SpiDevice> PositionInput for Ads8688Inputs<SPI> {
    type Error = Error<SPI::Error>;

    fn read_position(&mut self) -> Result<Position, ReadError<Self::Error>> {
        let InputChannels { delta_f, x, y } = self.channels;
        let [x_sample, y_sample] = self
            .adc
            .read_channels_then_select(&[x, y], delta_f)
            .map_err(ReadError::Converter)?;
        Ok(Position {
            x_angstrom: measured(&x_sample, Signal::X, |v| self.position.x.angstrom(v))?,
            y_angstrom: measured(&y_sample, Signal::Y, |v| self.position.y.angstrom(v))?,
        })
    }
}
