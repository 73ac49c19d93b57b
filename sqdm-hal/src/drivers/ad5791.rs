//! Analog Devices AD5791: 20-bit, ±1 LSB INL voltage-output DAC.
//!
//! # Bus
//!
//! * SPI **mode 1** (CPOL = 0, CPHA = 1): the AD5791 latches SDIN on the
//!   falling edge of SCLK and drives SDO on the rising edge. `SYNC` is the
//!   chip select of the [`SpiDevice`]; every frame is exactly 24 bits, and the
//!   chip acts on the rising edge of `SYNC`, so each frame is its own
//!   transaction.
//! * Writes tolerate a fast SCLK (tens of MHz); read-back has a much slower
//!   SDO timing, so clock the bus for the read-back limit of the datasheet
//!   if [`Ad5791::read_back`] is used.
//! * `LDAC` is assumed tied **low**, so the output follows the DAC register at
//!   the end of each DAC write. Boards holding `LDAC` high must call
//!   [`Ad5791::software_ldac`] after [`Ad5791::write_code`].
//!
//! # Frame
//!
//! ```text
//!  bit 23 | 22..20   | 19..0
//!  R/W̄   | register | data
//! ```
//!
//! Registers: 0b000 no-op, 0b001 DAC, 0b010 control, 0b011 clear code,
//! 0b100 software control.
//!
//! # Coding and references chosen
//!
//! This driver programs **offset binary** (`BIN/2sC = 1`): code 0 is `VREFN`,
//! code 0xFFFFF is `VREFP`, and `VOUT = VREFN + (VREFP − VREFN) · D /
//! (2^20 − 1)`. That matches [`Code`]'s straight-binary convention, so codes
//! go on the wire unchanged. The intended board uses **VREFP = +10 V,
//! VREFN = −10 V** (a 20 V span, the AD5791 evaluation-board arrangement),
//! giving LSB = 20 V / 1 048 575 ≈ 19.07 µV; [`Ad5791Config::new`] accepts
//! other references and picks the matching linearity compensation. The output
//! buffer is assumed in the unity-gain configuration (`RBUF = 1`, the
//! power-on value); the gain-of-two configuration changes the transfer
//! function and is not supported.
//!
//! # Power-up
//!
//! After power-on (and after [`Ad5791::software_reset`]) the control register
//! is `RBUF = 1, OPGND = 1, DACTRI = 1, BIN/2sC = 0`: the output is clamped
//! to ground and the DAC tristated, and codes would be read as two's
//! complement. [`Ad5791::init`] configures the coding while still clamped,
//! loads a safe code into the clear-code and DAC registers, and only then
//! releases the clamp.

use embedded_hal::spi::SpiDevice;

use crate::frontend::{
    BiasError, BiasOutput, BiasRange, CalibrationError, CalibrationField, Code, CodeScale,
    ToCodeError,
};

/// A 20-bit AD5791 DAC code (offset binary on the wire).
pub type Ad5791Code = Code<20>;

/// The AD5791's registers (frame bits 22..20).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[repr(u8)]
pub enum Register {
    /// No operation; used to clock out read-back data.
    Nop = 0b000,
    /// The 20-bit DAC register.
    Dac = 0b001,
    /// The control register, see [`ControlRegister`].
    Control = 0b010,
    /// The code loaded into the DAC register on `CLR`.
    ClearCode = 0b011,
    /// The software control register (`LDAC`, `CLR`, `RESET` bits).
    SoftwareControl = 0b100,
}

/// Software control register bit: update the output from the DAC register.
pub const SOFTWARE_LDAC: u32 = 1 << 0;
/// Software control register bit: load the clear code into the DAC register.
pub const SOFTWARE_CLR: u32 = 1 << 1;
/// Software control register bit: return to the power-on state.
pub const SOFTWARE_RESET: u32 = 1 << 2;

/// Mask of the 20 data bits of a frame.
const DATA_MASK: u32 = 0xF_FFFF;
/// The R/W̄ bit: 1 reads.
const READ_BIT: u32 = 1 << 23;

/// The 24-bit frame that writes `data` (low 20 bits) to `register`, as sent
/// MSB first. Example: DAC ← 0x80000 is `18 00 00`.
pub const fn write_frame(register: Register, data: u32) -> [u8; 3] {
    frame((register as u32) << 20 | (data & DATA_MASK))
}

/// The 24-bit frame that requests a read of `register`; the data arrives on
/// SDO during the *next* frame. Example: read DAC is `90 00 00`.
pub const fn read_frame(register: Register) -> [u8; 3] {
    frame(READ_BIT | (register as u32) << 20)
}

const fn frame(word: u32) -> [u8; 3] {
    let [_, high, mid, low] = word.to_be_bytes();
    [high, mid, low]
}

/// Linearity error compensation setting (control register `LIN COMP`,
/// bits 9..6), chosen by reference span `VREFP − VREFN`. Values are those of
/// the datasheet's control-register table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[repr(u8)]
pub enum LinearityCompensation {
    /// Span up to 10 V (power-on value), 0b0000.
    SpanUpTo10V = 0b0000,
    /// Span 10 V to 12 V, 0b1001.
    Span10To12V = 0b1001,
    /// Span 12 V to 16 V, 0b1010.
    Span12To16V = 0b1010,
    /// Span 16 V to 19 V, 0b1011.
    Span16To19V = 0b1011,
    /// Span 19 V to 20 V, 0b1100 (the ±10 V reference case).
    Span19To20V = 0b1100,
}

impl LinearityCompensation {
    /// The setting for a reference span, V (spans above 20 V are outside the
    /// datasheet; [`Ad5791Config::new`] rejects them before this is used).
    pub fn for_span(span_v: f32) -> Self {
        if span_v <= 10.0 {
            Self::SpanUpTo10V
        } else if span_v <= 12.0 {
            Self::Span10To12V
        } else if span_v <= 16.0 {
            Self::Span12To16V
        } else if span_v <= 19.0 {
            Self::Span16To19V
        } else {
            Self::Span19To20V
        }
    }
}

/// Contents of the control register (address 0b010, data bits 9..1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ControlRegister {
    /// `RBUF` (bit 1): 1 = internal amplifier A1 powered down, output buffer
    /// in unity gain (what this driver uses); 0 = gain-of-two configuration.
    pub rbuf: bool,
    /// `OPGND` (bit 2): 1 = output clamped to ground.
    pub output_clamped_to_ground: bool,
    /// `DACTRI` (bit 3): 1 = DAC tristated.
    pub dac_tristated: bool,
    /// `BIN/2sC` (bit 4): 1 = offset binary, 0 = two's complement.
    pub offset_binary: bool,
    /// `SDODIS` (bit 5): 1 = SDO disabled (read-back impossible).
    pub sdo_disabled: bool,
    /// `LIN COMP` (bits 9..6).
    pub linearity_compensation: LinearityCompensation,
}

impl ControlRegister {
    /// The power-on state: `RBUF = OPGND = DACTRI = 1`, two's complement,
    /// SDO enabled, `LIN COMP = 0000`; data bits `0x0000E`.
    pub const POWER_ON: Self = Self {
        rbuf: true,
        output_clamped_to_ground: true,
        dac_tristated: true,
        offset_binary: false,
        sdo_disabled: false,
        linearity_compensation: LinearityCompensation::SpanUpTo10V,
    };

    /// The 20 data bits of the register.
    pub const fn bits(self) -> u32 {
        (self.rbuf as u32) << 1
            | (self.output_clamped_to_ground as u32) << 2
            | (self.dac_tristated as u32) << 3
            | (self.offset_binary as u32) << 4
            | (self.sdo_disabled as u32) << 5
            | (self.linearity_compensation as u32) << 6
    }
}

/// The references of the intended board's bias DAC, `(VREFP, VREFN)` in V:
/// ±10 V. Stated here once; the emulated boards, the simulator's
/// converter model, the firmware and the host's windows all take the DAC
/// scale from [`Ad5791Config::board`].
pub const BOARD_REFERENCES_V: (f32, f32) = (10.0, -10.0);

/// Board configuration of one AD5791: its references.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Ad5791Config {
    scale: CodeScale<20>,
    linearity_compensation: LinearityCompensation,
}

impl Ad5791Config {
    /// Configuration for references `VREFP = vref_pos_v`, `VREFN = vref_neg_v`
    /// (volts, as buffered onto the force/sense pins), e.g. `(10.0, -10.0)`.
    ///
    /// Errors: `NotFinite` naming the reference; `OutsideDatasheetLimits`
    /// naming `PositiveReferenceVolts` unless `VREFP > 0 V` or the span
    /// `VREFP − VREFN` exceeds 20 V, naming `NegativeReferenceVolts` unless
    /// `VREFN <= 0 V`.
    pub fn new(vref_pos_v: f32, vref_neg_v: f32) -> Result<Self, CalibrationError> {
        use CalibrationError::{NotFinite, OutsideDatasheetLimits};
        use CalibrationField::{NegativeReferenceVolts, PositiveReferenceVolts};
        if !vref_pos_v.is_finite() {
            return Err(NotFinite(PositiveReferenceVolts));
        }
        if !vref_neg_v.is_finite() {
            return Err(NotFinite(NegativeReferenceVolts));
        }
        if vref_pos_v <= 0.0 {
            return Err(OutsideDatasheetLimits(PositiveReferenceVolts));
        }
        if vref_neg_v > 0.0 {
            return Err(OutsideDatasheetLimits(NegativeReferenceVolts));
        }
        let span_v = vref_pos_v - vref_neg_v;
        if span_v > 20.0 {
            return Err(OutsideDatasheetLimits(PositiveReferenceVolts));
        }
        Ok(Self {
            scale: CodeScale::from_end_codes(vref_neg_v, vref_pos_v)?,
            linearity_compensation: LinearityCompensation::for_span(span_v),
        })
    }

    /// The intended board: [`BOARD_REFERENCES_V`].
    pub fn board() -> Result<Self, CalibrationError> {
        Self::new(BOARD_REFERENCES_V.0, BOARD_REFERENCES_V.1)
    }

    /// Transfer function: code 0 = `VREFN`, code MAX = `VREFP`.
    pub fn scale(&self) -> &CodeScale<20> {
        &self.scale
    }

    /// Linearity compensation matching the reference span.
    pub fn linearity_compensation(&self) -> LinearityCompensation {
        self.linearity_compensation
    }

    /// The control register this driver writes: offset binary, SDO enabled,
    /// unity-gain buffer, matching `LIN COMP`, and the output either clamped
    /// and tristated (`clamped = true`) or driving normally.
    pub fn control(&self, clamped: bool) -> ControlRegister {
        ControlRegister {
            rbuf: true,
            output_clamped_to_ground: clamped,
            dac_tristated: clamped,
            offset_binary: true,
            sdo_disabled: false,
            linearity_compensation: self.linearity_compensation,
        }
    }
}

/// AD5791 driver error.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Error<E> {
    /// The SPI transaction failed.
    Spi(E),
    /// A voltage had no code (nothing was written).
    Conversion(ToCodeError<20>),
}

/// AD5791 on an [`SpiDevice`] (mode 1, 8-bit words).
#[derive(Debug)]
pub struct Ad5791<SPI> {
    spi: SPI,
    config: Ad5791Config,
}

impl<SPI> Ad5791<SPI> {
    /// Wraps the device; sends nothing. Call [`Ad5791::init`] before use.
    pub const fn new(spi: SPI, config: Ad5791Config) -> Self {
        Self { spi, config }
    }

    /// The board configuration.
    pub fn config(&self) -> &Ad5791Config {
        &self.config
    }

    /// Shorthand for `config().scale()`.
    pub fn scale(&self) -> &CodeScale<20> {
        self.config.scale()
    }

    /// Gives the SPI device back.
    pub fn release(self) -> SPI {
        self.spi
    }
}

impl<SPI: SpiDevice> Ad5791<SPI> {
    /// Leaves the power-on (clamped, tristated) state with `initial` on the
    /// output. Four frames; with ±10 V references and `initial` = 0x80000:
    ///
    /// 1. `20 03 1E` control: `LIN COMP` 1100, offset binary, still clamped
    ///    (`OPGND = DACTRI = 1`), `RBUF = 1`;
    /// 2. `38 00 00` clear code ← `initial`, so a `CLR` pulse goes to the safe
    ///    code rather than to code 0 (= `VREFN` in offset binary);
    /// 3. `18 00 00` DAC ← `initial`;
    /// 4. `20 03 12` control: clamp and tristate released.
    ///
    /// Safe to repeat on a running DAC; the output then sits at ground for
    /// the duration of the four frames.
    pub fn init(&mut self, initial: Ad5791Code) -> Result<(), Error<SPI::Error>> {
        self.write_register(Register::Control, self.config.control(true).bits())?;
        self.set_clear_code(initial)?;
        self.write_code(initial)?;
        self.write_register(Register::Control, self.config.control(false).bits())
    }

    /// Writes the DAC register: one frame `1D DD DD` with the 20-bit code
    /// `D DD DD` (e.g. 0xFFFFF → `1F FF FF`). With `LDAC` low the output
    /// changes when the frame ends.
    pub fn write_code(&mut self, code: Ad5791Code) -> Result<(), Error<SPI::Error>> {
        self.write_register(Register::Dac, code.raw())
    }

    /// Converts `volts` with [`Ad5791::scale`] and writes it. Returns the
    /// code written; a NaN or out-of-span request is an
    /// [`Error::Conversion`] and nothing is sent.
    pub fn write_volts(&mut self, volts: f32) -> Result<Ad5791Code, Error<SPI::Error>> {
        let code = self.scale().to_code(volts).map_err(Error::Conversion)?;
        self.write_code(code)?;
        Ok(code)
    }

    /// Reads the DAC register back: frame `90 00 00` (read request), then
    /// frame `00 00 00` (no-op) during which SDO carries 24 bits whose low 20
    /// are the register contents; the top 4 bits are ignored.
    pub fn read_back(&mut self) -> Result<Ad5791Code, Error<SPI::Error>> {
        self.read_register(Register::Dac).map(Code::from_low_bits)
    }

    /// Reads the control register's 20 data bits (frames `A0 00 00`,
    /// `00 00 00`), e.g. to compare with [`Ad5791Config::control`]`(false)`.
    pub fn read_control_bits(&mut self) -> Result<u32, Error<SPI::Error>> {
        self.read_register(Register::Control)
    }

    /// Writes the clear-code register: frame `3D DD DD`.
    pub fn set_clear_code(&mut self, code: Ad5791Code) -> Result<(), Error<SPI::Error>> {
        self.write_register(Register::ClearCode, code.raw())
    }

    /// Loads the clear code into the DAC register (software `CLR`): frame
    /// `40 00 02`.
    pub fn clear(&mut self) -> Result<(), Error<SPI::Error>> {
        self.write_register(Register::SoftwareControl, SOFTWARE_CLR)
    }

    /// Updates the output from the DAC register (software `LDAC`): frame
    /// `40 00 01`. Only needed when the `LDAC` pin is held high.
    pub fn software_ldac(&mut self) -> Result<(), Error<SPI::Error>> {
        self.write_register(Register::SoftwareControl, SOFTWARE_LDAC)
    }

    /// Returns the chip to its power-on state (software `RESET`): frame
    /// `40 00 04`. The output is clamped to ground afterwards and the chip
    /// is back in two's complement: call [`Ad5791::init`] again.
    pub fn software_reset(&mut self) -> Result<(), Error<SPI::Error>> {
        self.write_register(Register::SoftwareControl, SOFTWARE_RESET)
    }

    fn write_register(&mut self, register: Register, data: u32) -> Result<(), Error<SPI::Error>> {
        self.spi
            .write(&write_frame(register, data))
            .map_err(Error::Spi)
    }

    /// Two transactions: `SYNC` must rise between the read request and the
    /// frame that clocks the data out.
    fn read_register(&mut self, register: Register) -> Result<u32, Error<SPI::Error>> {
        self.spi.write(&read_frame(register)).map_err(Error::Spi)?;
        let mut reply = write_frame(Register::Nop, 0);
        self.spi.transfer_in_place(&mut reply).map_err(Error::Spi)?;
        let [high, mid, low] = reply;
        Ok(u32::from_be_bytes([0, high, mid, low]) & DATA_MASK)
    }
}

/// An AD5791 behind a safe bias window: the [`BiasOutput`] of the board.
#[derive(Debug)]
pub struct Ad5791Bias<SPI> {
    dac: Ad5791<SPI>,
    range: BiasRange,
}

impl<SPI> Ad5791Bias<SPI> {
    /// Guards `dac` with `range`, re-checked against the DAC's scale
    /// (`OutsideConverterSpan` if it does not fit). Sends nothing.
    pub fn new(dac: Ad5791<SPI>, range: BiasRange) -> Result<Self, CalibrationError> {
        let range = range.check_within(dac.scale())?;
        Ok(Self { dac, range })
    }

    /// The guarded DAC (read-only: writes must go through the window).
    pub fn dac(&self) -> &Ad5791<SPI> {
        &self.dac
    }

    /// Gives the DAC and window back.
    pub fn release(self) -> (Ad5791<SPI>, BiasRange) {
        (self.dac, self.range)
    }
}

impl<SPI: SpiDevice> Ad5791Bias<SPI> {
    /// [`Ad5791::init`] with the code for `initial_v`, which must be inside
    /// the window. Returns the voltage of the code written.
    pub fn init(&mut self, initial_v: f32) -> Result<f32, BiasError<Error<SPI::Error>>> {
        let code = self.code_for(initial_v)?;
        self.dac.init(code).map_err(BiasError::Converter)?;
        Ok(self.dac.scale().to_volts(code))
    }

    /// The output voltage the DAC register currently holds, V (read-back).
    pub fn read_back(&mut self) -> Result<f32, Error<SPI::Error>> {
        let code = self.dac.read_back()?;
        Ok(self.dac.scale().to_volts(code))
    }

    fn code_for(&self, volts: f32) -> Result<Ad5791Code, BiasError<Error<SPI::Error>>> {
        let volts = self.range.check(volts)?;
        self.dac
            .scale()
            .to_code(volts)
            .map_err(|error| match error {
                ToCodeError::Saturated(saturated) => BiasError::Saturated(saturated.end),
                ToCodeError::NotANumber => BiasError::NotANumber,
            })
    }
}

impl<SPI: SpiDevice> BiasOutput for Ad5791Bias<SPI> {
    type Error = Error<SPI::Error>;

    /// One frame (`1D DD DD`) when accepted; nothing is sent when refused.
    fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<Self::Error>> {
        let code = self.code_for(volts)?;
        self.dac.write_code(code).map_err(BiasError::Converter)?;
        Ok(self.dac.scale().to_volts(code))
    }

    fn bias_range(&self) -> BiasRange {
        self.range
    }
}
