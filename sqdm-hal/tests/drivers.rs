//! Transaction-exact tests of the AD5791 and ADS8688 drivers against
//! `embedded-hal-mock`, and of their front-end glue.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use embedded_hal::spi::{ErrorKind, ErrorType, Operation, SpiDevice};
use embedded_hal_mock::eh1::spi::{Mock, Transaction};

use sqdm_hal::frontend::{
    AxisCalibration, BiasError, BiasOutput, BiasRange, CalibrationError, CalibrationField, Code,
    DeltaFCalibration, DeltaFInput, FrontEnd, PositionCalibration, PositionInput, RangeEnd,
    ReadError, Saturated, Signal, ToCodeError,
};

/// One write-only SPI transaction (one chip-select assertion).
fn write(bytes: &[u8]) -> Vec<Transaction<u8>> {
    vec![
        Transaction::transaction_start(),
        Transaction::write_vec(bytes.to_vec()),
        Transaction::transaction_end(),
    ]
}

/// One full-duplex SPI transaction: `sent` on MOSI, `received` on MISO.
fn transfer(sent: &[u8], received: &[u8]) -> Vec<Transaction<u8>> {
    vec![
        Transaction::transaction_start(),
        Transaction::transfer_in_place(sent.to_vec(), received.to_vec()),
        Transaction::transaction_end(),
    ]
}

/// Float comparison for values that went through an `f32` reference (4.096 V
/// is not exact in binary, so 2.5 · Vref lands a few ulp off 10.24).
#[track_caller]
fn assert_close(actual: f32, expected: f32) {
    let tolerance = 4.0 * f32::EPSILON * expected.abs().max(1.0);
    assert!(
        (actual - expected).abs() <= tolerance,
        "{actual} is not within {tolerance} of {expected}"
    );
}

fn mock(frames: Vec<Vec<Transaction<u8>>>) -> Mock<u8> {
    let expectations: Vec<Transaction<u8>> = frames.into_iter().flatten().collect();
    Mock::new(&expectations)
}

/// A device whose every transaction fails, standing in for a broken bus.
struct FailingSpi;

impl ErrorType for FailingSpi {
    type Error = ErrorKind;
}

impl SpiDevice for FailingSpi {
    fn transaction(&mut self, _: &mut [Operation<'_, u8>]) -> Result<(), ErrorKind> {
        Err(ErrorKind::Other)
    }
}

/// Delegates to a mock but fails the `fail_at`-th transaction (1-based)
/// without consuming any expectation.
struct FlakySpi {
    inner: Mock<u8>,
    calls: usize,
    fail_at: usize,
}

impl ErrorType for FlakySpi {
    type Error = ErrorKind;
}

impl SpiDevice for FlakySpi {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), ErrorKind> {
        self.calls += 1;
        if self.calls == self.fail_at {
            Err(ErrorKind::Overrun)
        } else {
            self.inner.transaction(operations)
        }
    }
}

mod ad5791 {
    use super::*;
    use sqdm_hal::drivers::ad5791::{
        read_frame, write_frame, Ad5791, Ad5791Bias, Ad5791Config, ControlRegister, Error,
        LinearityCompensation, Register,
    };

    fn config() -> Ad5791Config {
        Ad5791Config::new(10.0, -10.0).unwrap()
    }

    fn code(raw: u32) -> Code<20> {
        Code::from_raw(raw).unwrap()
    }

    #[test]
    fn frames_pack_rw_address_and_data() {
        assert_eq!(write_frame(Register::Dac, 0x8_0000), [0x18, 0x00, 0x00]);
        assert_eq!(write_frame(Register::Control, 0x312), [0x20, 0x03, 0x12]);
        assert_eq!(
            write_frame(Register::ClearCode, 0xF_FFFF),
            [0x3F, 0xFF, 0xFF]
        );
        assert_eq!(
            write_frame(Register::SoftwareControl, 0b100),
            [0x40, 0x00, 0x04]
        );
        // Data wider than 20 bits cannot leak into the address field.
        assert_eq!(write_frame(Register::Dac, 0xFFF_FFFF), [0x1F, 0xFF, 0xFF]);
        assert_eq!(read_frame(Register::Dac), [0x90, 0x00, 0x00]);
        assert_eq!(read_frame(Register::Control), [0xA0, 0x00, 0x00]);
        assert_eq!(write_frame(Register::Nop, 0), [0x00, 0x00, 0x00]);
    }

    #[test]
    fn control_register_bits() {
        assert_eq!(ControlRegister::POWER_ON.bits(), 0x0_000E);
        assert_eq!(config().control(true).bits(), 0x31E);
        assert_eq!(config().control(false).bits(), 0x312);
    }

    #[test]
    fn config_picks_linearity_compensation_and_validates() {
        use CalibrationError::*;
        use CalibrationField::*;
        assert_eq!(
            config().linearity_compensation(),
            LinearityCompensation::Span19To20V
        );
        let lc = |p, n| Ad5791Config::new(p, n).unwrap().linearity_compensation();
        assert_eq!(lc(5.0, -5.0), LinearityCompensation::SpanUpTo10V);
        assert_eq!(lc(6.0, -5.0), LinearityCompensation::Span10To12V);
        assert_eq!(lc(8.0, -8.0), LinearityCompensation::Span12To16V);
        assert_eq!(lc(9.5, -9.5), LinearityCompensation::Span16To19V);
        assert_eq!(lc(10.0, 0.0), LinearityCompensation::SpanUpTo10V);
        assert_eq!(
            Ad5791Config::new(f32::NAN, -10.0),
            Err(NotFinite(PositiveReferenceVolts))
        );
        assert_eq!(
            Ad5791Config::new(10.0, f32::NEG_INFINITY),
            Err(NotFinite(NegativeReferenceVolts))
        );
        assert_eq!(
            Ad5791Config::new(0.0, -10.0),
            Err(OutsideDatasheetLimits(PositiveReferenceVolts))
        );
        assert_eq!(
            Ad5791Config::new(10.0, 1.0),
            Err(OutsideDatasheetLimits(NegativeReferenceVolts))
        );
        assert_eq!(
            Ad5791Config::new(12.0, -12.0),
            Err(OutsideDatasheetLimits(PositiveReferenceVolts))
        );
    }

    #[test]
    fn init_leaves_power_up_clamp_after_loading_safe_code() {
        let mut spi = mock(vec![
            write(&[0x20, 0x03, 0x1E]), // offset binary, LIN COMP 1100, still clamped
            write(&[0x38, 0x00, 0x00]), // clear code ← 0x80000
            write(&[0x18, 0x00, 0x00]), // DAC ← 0x80000
            write(&[0x20, 0x03, 0x12]), // OPGND = DACTRI = 0
        ]);
        let mut dac = Ad5791::new(spi.clone(), config());
        dac.init(Code::MID).unwrap();
        spi.done();
    }

    #[test]
    fn write_code_frames() {
        let mut spi = mock(vec![
            write(&[0x1F, 0xFF, 0xFF]),
            write(&[0x10, 0x00, 0x00]),
            write(&[0x11, 0x23, 0x45]),
            write(&[0x10, 0x00, 0x01]),
        ]);
        let mut dac = Ad5791::new(spi.clone(), config());
        dac.write_code(Code::MAX).unwrap();
        dac.write_code(Code::MIN).unwrap();
        dac.write_code(code(0x1_2345)).unwrap();
        dac.write_code(code(1)).unwrap();
        spi.done();
    }

    #[test]
    fn write_volts_converts_and_refuses_out_of_span() {
        let mut spi = mock(vec![
            write(&[0x1F, 0xFF, 0xFF]), // +10 V = VREFP
            write(&[0x10, 0x00, 0x00]), // −10 V = VREFN
        ]);
        let mut dac = Ad5791::new(spi.clone(), config());
        assert_eq!(dac.write_volts(10.0), Ok(Code::MAX));
        assert_eq!(dac.write_volts(-10.0), Ok(Code::MIN));
        // Nothing is sent for these: the mock has no further expectations.
        assert_eq!(
            dac.write_volts(10.5),
            Err(Error::Conversion(ToCodeError::Saturated(Saturated {
                nearest: Code::MAX,
                end: RangeEnd::High
            })))
        );
        assert_eq!(
            dac.write_volts(f32::NEG_INFINITY),
            Err(Error::Conversion(ToCodeError::Saturated(Saturated {
                nearest: Code::MIN,
                end: RangeEnd::Low
            })))
        );
        assert_eq!(
            dac.write_volts(f32::NAN),
            Err(Error::Conversion(ToCodeError::NotANumber))
        );
        spi.done();
    }

    #[test]
    fn read_back_is_request_then_nop_frame() {
        let mut spi = mock(vec![
            write(&[0x90, 0x00, 0x00]),
            // The top nibble (R/W̄ + address echo) is ignored.
            transfer(&[0x00, 0x00, 0x00], &[0x98, 0x76, 0x54]),
            write(&[0xA0, 0x00, 0x00]),
            transfer(&[0x00, 0x00, 0x00], &[0x20, 0x03, 0x12]),
        ]);
        let mut dac = Ad5791::new(spi.clone(), config());
        assert_eq!(dac.read_back(), Ok(code(0x8_7654)));
        assert_eq!(dac.read_control_bits(), Ok(0x312));
        spi.done();
    }

    #[test]
    fn software_control_frames() {
        let mut spi = mock(vec![
            write(&[0x3F, 0xFF, 0xFF]),
            write(&[0x40, 0x00, 0x02]),
            write(&[0x40, 0x00, 0x01]),
            write(&[0x40, 0x00, 0x04]),
        ]);
        let mut dac = Ad5791::new(spi.clone(), config());
        dac.set_clear_code(Code::MAX).unwrap();
        dac.clear().unwrap();
        dac.software_ldac().unwrap();
        dac.software_reset().unwrap();
        spi.done();
    }

    #[test]
    fn spi_error_propagates() {
        let mut dac = Ad5791::new(FailingSpi, config());
        assert_eq!(dac.write_code(Code::MID), Err(Error::Spi(ErrorKind::Other)));
        assert_eq!(dac.init(Code::MID), Err(Error::Spi(ErrorKind::Other)));
        assert_eq!(dac.read_back(), Err(Error::Spi(ErrorKind::Other)));
        assert_eq!(dac.write_volts(1.0), Err(Error::Spi(ErrorKind::Other)));
        // The second frame of a read failing is reported too.
        let mut spi = mock(vec![write(&[0x90, 0x00, 0x00])]);
        let mut dac = Ad5791::new(
            FlakySpi {
                inner: spi.clone(),
                calls: 0,
                fail_at: 2,
            },
            config(),
        );
        assert_eq!(dac.read_back(), Err(Error::Spi(ErrorKind::Overrun)));
        spi.done();
    }

    fn bias(spi: Mock<u8>) -> Ad5791Bias<Mock<u8>> {
        let dac = Ad5791::new(spi, config());
        let range = BiasRange::new(-2.0, 2.0, dac.scale()).unwrap();
        Ad5791Bias::new(dac, range).unwrap()
    }

    #[test]
    fn bias_writes_inside_window_and_reports_quantised_volts() {
        let lsb = 20.0 / f64::from(0xF_FFFFu32);
        // 1.0 V → round(11 V / LSB) = 576716 = 0x8CCCC.
        let mut spi = mock(vec![write(&[0x18, 0xCC, 0xCC]), write(&[0x16, 0x66, 0x66])]);
        let mut bias = bias(spi.clone());
        let written = bias.write_bias(1.0).unwrap();
        assert_eq!(written, (-10.0 + lsb * f64::from(0x8_CCCCu32)) as f32);
        assert!((written - 1.0).abs() <= 0.5 * lsb as f32);
        bias.write_bias(-2.0).unwrap(); // 8 V / LSB = 419430 = 0x66666
        assert_eq!(bias.bias_range().max_v(), 2.0);
        spi.done();
    }

    #[test]
    fn bias_refuses_outside_window_without_writing() {
        let mut spi = mock(vec![]);
        let mut bias = bias(spi.clone());
        let range = bias.bias_range();
        assert_eq!(
            bias.write_bias(2.5),
            Err(BiasError::OutsideSafeRange {
                requested_v: 2.5,
                range
            })
        );
        assert_eq!(
            bias.write_bias(-2.0001),
            Err(BiasError::OutsideSafeRange {
                requested_v: -2.0001,
                range
            })
        );
        assert!(matches!(
            bias.write_bias(f32::INFINITY),
            Err(BiasError::OutsideSafeRange { .. })
        ));
        assert_eq!(bias.write_bias(f32::NAN), Err(BiasError::NotANumber));
        assert!(bias.init(5.0).is_err());
        spi.done();
    }

    #[test]
    fn bias_init_and_read_back() {
        let mut spi = mock(vec![
            write(&[0x20, 0x03, 0x1E]),
            write(&[0x38, 0x00, 0x00]),
            write(&[0x18, 0x00, 0x00]),
            write(&[0x20, 0x03, 0x12]),
            write(&[0x90, 0x00, 0x00]),
            transfer(&[0x00, 0x00, 0x00], &[0x18, 0x00, 0x00]),
        ]);
        let mut bias = bias(spi.clone());
        // 0 V is a tie between 0x7FFFF and 0x80000; it rounds up to mid-scale.
        let initial = bias.init(0.0).unwrap();
        assert!(initial.abs() <= 10.0e-6);
        assert_eq!(bias.read_back(), Ok(initial));
        spi.done();
    }

    #[test]
    fn bias_window_must_fit_the_dac() {
        let narrow = Ad5791::new(FailingSpi, Ad5791Config::new(5.0, -5.0).unwrap());
        let wide = BiasRange::new(-8.0, 8.0, config().scale()).unwrap();
        assert_eq!(
            Ad5791Bias::new(narrow, wide).err(),
            Some(CalibrationError::OutsideConverterSpan(
                CalibrationField::MinVolts
            ))
        );
    }

    #[test]
    fn bias_spi_error_is_converter_error() {
        let dac = Ad5791::new(FailingSpi, config());
        let range = BiasRange::new(-1.0, 1.0, dac.scale()).unwrap();
        let mut bias = Ad5791Bias::new(dac, range).unwrap();
        assert_eq!(
            bias.write_bias(0.5),
            Err(BiasError::Converter(Error::Spi(ErrorKind::Other)))
        );
    }
}

mod ads8688 {
    use super::*;
    use sqdm_hal::drivers::ads8688::{
        command, Ads8688, Ads8688Config, Ads8688Inputs, Channel, Error, InputChannels, InputRange,
    };

    const LSB_10V24: f32 = 312.5e-6;

    fn config() -> Ads8688Config {
        use InputRange::*;
        Ads8688Config::with_internal_reference([
            PlusMinus2_5Vref,
            PlusMinus1_25Vref,
            PlusMinus0_625Vref,
            ZeroTo2_5Vref,
            ZeroTo1_25Vref,
            PlusMinus2_5Vref,
            PlusMinus2_5Vref,
            PlusMinus2_5Vref,
        ])
        .unwrap()
    }

    /// A 32-bit command frame and the 16-bit result clocked out in its second half.
    fn conversion(command: [u8; 2], result: u16) -> Vec<Transaction<u8>> {
        let [high, low] = result.to_be_bytes();
        transfer(&[command[0], command[1], 0, 0], &[0, 0, high, low])
    }

    const MAN_CH0: [u8; 2] = [0xC0, 0x00];
    const MAN_CH1: [u8; 2] = [0xC4, 0x00];
    const MAN_CH2: [u8; 2] = [0xC8, 0x00];

    #[test]
    fn command_words() {
        assert_eq!(command::manual_channel(Channel::Ch0), 0xC000);
        assert_eq!(command::manual_channel(Channel::Ch1), 0xC400);
        assert_eq!(command::manual_channel(Channel::Ch7), 0xDC00);
        assert_eq!(Channel::Ch0.range_register(), 0x05);
        assert_eq!(Channel::Ch7.range_register(), 0x0C);
        assert_eq!(Channel::from_index(8), None);
        assert_eq!(
            InputRange::from_register_value(0x06),
            Some(InputRange::ZeroTo1_25Vref)
        );
        assert_eq!(InputRange::from_register_value(0x03), None);
    }

    #[test]
    fn config_scales_follow_ranges() {
        let c = config();
        assert_close(c.scale(Channel::Ch0).min_volts(), -10.24);
        assert_close(c.scale(Channel::Ch0).volts_per_lsb(), LSB_10V24);
        assert_close(c.scale(Channel::Ch1).min_volts(), -5.12);
        assert_close(c.scale(Channel::Ch2).min_volts(), -2.56);
        assert_eq!(c.scale(Channel::Ch3).min_volts(), 0.0);
        assert_close(c.scale(Channel::Ch3).volts_per_lsb(), 156.25e-6);
        assert_close(c.scale(Channel::Ch4).max_volts(), 5.12 - 78.125e-6);
        let ranges = [InputRange::PlusMinus2_5Vref; 8];
        assert_eq!(
            Ads8688Config::new(f32::NAN, ranges),
            Err(CalibrationError::NotFinite(
                CalibrationField::ReferenceVolts
            ))
        );
        assert_eq!(
            Ads8688Config::new(0.0, ranges),
            Err(CalibrationError::NotPositive(
                CalibrationField::ReferenceVolts
            ))
        );
    }

    #[test]
    fn init_resets_then_programs_every_range() {
        let mut spi = mock(vec![
            write(&[0x85, 0x00, 0x00, 0x00]),
            write(&[0x0B, 0x00, 0x00]), // Ch0 (reg 0x05) ← ±2.5·Vref
            write(&[0x0D, 0x01, 0x00]), // Ch1 (reg 0x06) ← ±1.25·Vref
            write(&[0x0F, 0x02, 0x00]), // Ch2 (reg 0x07) ← ±0.625·Vref
            write(&[0x11, 0x05, 0x00]), // Ch3 (reg 0x08) ← 0..2.5·Vref
            write(&[0x13, 0x06, 0x00]), // Ch4 (reg 0x09) ← 0..1.25·Vref
            write(&[0x15, 0x00, 0x00]),
            write(&[0x17, 0x00, 0x00]),
            write(&[0x19, 0x00, 0x00]), // Ch7 (reg 0x0C)
        ]);
        let mut adc = Ads8688::new(spi.clone(), config());
        adc.init().unwrap();
        assert_eq!(adc.selected(), None);
        spi.done();
    }

    #[test]
    fn verify_ranges_reads_registers_back() {
        let registers = [0x00u8, 0x01, 0x02, 0x05, 0x06, 0x00, 0x00, 0x00];
        let good: Vec<_> = registers
            .iter()
            .enumerate()
            .map(|(n, &value)| transfer(&[(0x05 + n as u8) << 1, 0, 0], &[0, 0, value]))
            .collect();
        let mut spi = mock(good);
        let mut adc = Ads8688::new(spi.clone(), config());
        adc.verify_ranges().unwrap();
        spi.done();

        let mut spi = mock(vec![
            transfer(&[0x0A, 0, 0], &[0, 0, 0x00]),
            transfer(&[0x0C, 0, 0], &[0, 0, 0x00]), // Ch1 should be 0x01
        ]);
        let mut adc = Ads8688::new(spi.clone(), config());
        assert_eq!(
            adc.verify_ranges(),
            Err(Error::RangeMismatch {
                channel: Channel::Ch1,
                expected: InputRange::PlusMinus1_25Vref,
                read_back: 0x00
            })
        );
        spi.done();
    }

    #[test]
    fn read_channels_pipelines_and_tags_results() {
        let mut spi = mock(vec![
            // First call: prime Ch0, then each frame selects the next channel.
            conversion(MAN_CH0, 0x1234), // belongs to nothing known: discarded
            conversion(MAN_CH1, 0x8000), // Ch0
            conversion(MAN_CH2, 0xC000), // Ch1
            conversion(MAN_CH0, 0x0001), // Ch2, and re-selects Ch0
            // Second call: Ch0 already selected, exactly three frames.
            conversion(MAN_CH1, 0x8001),
            conversion(MAN_CH2, 0x8002),
            conversion(MAN_CH0, 0x8003),
        ]);
        let mut adc = Ads8688::new(spi.clone(), config());
        let channels = [Channel::Ch0, Channel::Ch1, Channel::Ch2];

        let [ch0, ch1, ch2] = adc.read_channels(&channels).unwrap();
        assert_eq!((ch0.channel(), ch0.code().raw()), (Channel::Ch0, 0x8000));
        assert_eq!((ch1.channel(), ch1.code().raw()), (Channel::Ch1, 0xC000));
        assert_eq!((ch2.channel(), ch2.code().raw()), (Channel::Ch2, 0x0001));
        assert_eq!(ch0.volts(), Ok(0.0));
        assert_close(ch1.volts().unwrap(), 2.56); // ±5.12 V range, 3/4 scale
        assert_close(ch2.volts().unwrap(), -2.56 + 78.125e-6); // ±2.56 V range, 1 LSB
        assert_eq!(adc.selected(), Some(Channel::Ch0));

        let [ch0, ch1, ch2] = adc.read_channels(&channels).unwrap();
        assert_close(ch0.volts().unwrap(), LSB_10V24);
        assert_eq!(ch1.code().raw(), 0x8002);
        assert_eq!(ch2.code().raw(), 0x8003);
        spi.done();
    }

    #[test]
    fn read_channel_single_and_repeated() {
        let mut spi = mock(vec![
            conversion([0xCC, 0x00], 0xAAAA), // prime Ch3
            conversion([0xCC, 0x00], 0x4000), // Ch3
            conversion([0xCC, 0x00], 0x4001), // Ch3 again, no priming
        ]);
        let mut adc = Ads8688::new(spi.clone(), config());
        let s = adc.read_channel(Channel::Ch3).unwrap();
        assert_eq!(s.channel(), Channel::Ch3);
        assert_close(s.volts().unwrap(), 2.56); // 0..10.24 V range, 1/4 scale
        assert_eq!(adc.read_channel(Channel::Ch3).unwrap().code().raw(), 0x4001);
        spi.done();
    }

    #[test]
    fn select_channel_saves_priming_and_empty_read_sends_nothing() {
        let mut spi = mock(vec![
            conversion(MAN_CH2, 0xFFFF),
            conversion(MAN_CH2, 0x9000),
        ]);
        let mut adc = Ads8688::new(spi.clone(), config());
        adc.select_channel(Channel::Ch2).unwrap();
        assert_eq!(adc.selected(), Some(Channel::Ch2));
        let [] = adc.read_channels(&[]).unwrap();
        assert_eq!(adc.read_channel(Channel::Ch2).unwrap().code().raw(), 0x9000);
        spi.done();
    }

    #[test]
    fn non_conversion_frames_forget_the_selection() {
        let mut spi = mock(vec![
            conversion(MAN_CH0, 0),
            conversion(MAN_CH0, 0x8000),
            write(&[0x82, 0x00, 0x00, 0x00]), // standby
            conversion(MAN_CH0, 0),           // priming again
            conversion(MAN_CH0, 0x8000),
            write(&[0x83, 0x00, 0x00, 0x00]), // power down
            write(&[0x03, 0xFF, 0x00]),       // program register 0x01 ← 0xFF
            transfer(&[0x02, 0x00, 0x00], &[0x00, 0x00, 0xFF]),
        ]);
        let mut adc = Ads8688::new(spi.clone(), config());
        adc.read_channel(Channel::Ch0).unwrap();
        adc.standby().unwrap();
        assert_eq!(adc.selected(), None);
        adc.read_channel(Channel::Ch0).unwrap();
        adc.power_down().unwrap();
        adc.write_program_register(0x01, 0xFF).unwrap();
        assert_eq!(adc.read_program_register(0x01), Ok(0xFF));
        assert_eq!(adc.selected(), None);
        spi.done();
    }

    #[test]
    fn spi_error_propagates() {
        let mut adc = Ads8688::new(FailingSpi, config());
        assert_eq!(adc.init(), Err(Error::Spi(ErrorKind::Other)));
        assert_eq!(
            adc.read_channel(Channel::Ch0).err(),
            Some(Error::Spi(ErrorKind::Other))
        );
        assert_eq!(adc.verify_ranges(), Err(Error::Spi(ErrorKind::Other)));
    }

    #[test]
    fn spi_error_mid_sequence_forces_priming_next_time() {
        let mut spi = mock(vec![
            conversion(MAN_CH0, 0), // prime
            // (second frame fails, consuming nothing)
            conversion(MAN_CH0, 0), // selection unknown: prime again
            conversion(MAN_CH1, 0x8000),
            conversion(MAN_CH0, 0x8000),
        ]);
        let mut adc = Ads8688::new(
            FlakySpi {
                inner: spi.clone(),
                calls: 0,
                fail_at: 2,
            },
            config(),
        );
        let channels = [Channel::Ch0, Channel::Ch1];
        assert_eq!(
            adc.read_channels(&channels).err(),
            Some(Error::Spi(ErrorKind::Overrun))
        );
        assert_eq!(adc.selected(), None);
        assert!(adc.read_channels(&channels).is_ok());
        spi.done();
    }

    fn inputs(spi: Mock<u8>) -> Ads8688Inputs<Mock<u8>> {
        let ranges = [InputRange::PlusMinus2_5Vref; 8];
        let adc = Ads8688::new(spi, Ads8688Config::with_internal_reference(ranges).unwrap());
        Ads8688Inputs::new(
            adc,
            InputChannels {
                delta_f: Channel::Ch0,
                x: Channel::Ch1,
                y: Channel::Ch2,
            },
            DeltaFCalibration::new(10.0, -1.0).unwrap(), // 10 Hz/V, −1 Hz
            PositionCalibration::new(
                AxisCalibration::new(100.0, 0.0).unwrap(),  // 100 Å/V
                AxisCalibration::new(-50.0, 10.0).unwrap(), // −50 Å/V, +10 Å
            ),
        )
    }

    #[test]
    fn inputs_cost_three_frames_per_sample_in_loop_order() {
        let mut spi = mock(vec![
            // Sample 1: Δf primes its channel once.
            conversion(MAN_CH0, 0x0000), // discarded
            conversion(MAN_CH1, 0xA000), // Δf: +2.56 V (8192 LSB of 312.5 µV)
            conversion(MAN_CH2, 0x9000), // x: +1.28 V
            conversion(MAN_CH0, 0x7000), // y: −1.28 V
            // Sample 2: three frames.
            conversion(MAN_CH1, 0x8000), // Δf: 0 V
            conversion(MAN_CH2, 0x8000), // x: 0 V
            conversion(MAN_CH0, 0x8000), // y: 0 V
        ]);
        let mut inputs = inputs(spi.clone());

        assert_close(inputs.read_delta_f().unwrap(), 10.0 * 2.56 - 1.0);
        let p = inputs.read_position().unwrap();
        assert_close(p.x_angstrom, 128.0);
        assert_close(p.y_angstrom, -50.0 * -1.28 + 10.0);

        assert_eq!(inputs.read_delta_f(), Ok(-1.0));
        let p = inputs.read_position().unwrap();
        assert_eq!((p.x_angstrom, p.y_angstrom), (0.0, 10.0));
        spi.done();
    }

    #[test]
    fn inputs_other_order_still_correct() {
        let mut spi = mock(vec![
            conversion(MAN_CH1, 0x0000), // prime x
            conversion(MAN_CH2, 0x9000), // x
            conversion(MAN_CH0, 0x8000), // y, selects Δf
            conversion(MAN_CH1, 0x8000), // Δf, selects x
            conversion(MAN_CH0, 0x0000), // Δf again: x is selected, so prime Δf
            conversion(MAN_CH1, 0x8800), // Δf
        ]);
        let mut inputs = inputs(spi.clone());
        assert_close(inputs.read_position().unwrap().x_angstrom, 128.0);
        assert_eq!(inputs.read_delta_f(), Ok(-1.0));
        assert_close(inputs.read_delta_f().unwrap(), 10.0 * 0.64 - 1.0);
        spi.done();
    }

    #[test]
    fn inputs_report_saturation_per_signal() {
        let top = 10.24 - LSB_10V24;
        let mut spi = mock(vec![
            conversion(MAN_CH0, 0x0000), // prime
            conversion(MAN_CH1, 0xFFFF), // Δf at the top code
            conversion(MAN_CH2, 0x8000), // x fine
            conversion(MAN_CH0, 0x0000), // y at the bottom code
        ]);
        let mut inputs = inputs(spi.clone());
        match inputs.read_delta_f() {
            Err(ReadError::Saturated {
                signal: Signal::DeltaF,
                end: RangeEnd::High,
                clipped,
            }) => assert_close(clipped, 10.0 * top - 1.0),
            other => panic!("expected Δf saturation, got {other:?}"),
        }
        match inputs.read_position() {
            Err(ReadError::Saturated {
                signal: Signal::Y,
                end: RangeEnd::Low,
                clipped,
            }) => assert_close(clipped, -50.0 * -10.24 + 10.0),
            other => panic!("expected y saturation, got {other:?}"),
        }
        spi.done();
    }

    #[test]
    fn inputs_spi_error_is_converter_error() {
        let ranges = [InputRange::PlusMinus2_5Vref; 8];
        let adc = Ads8688::new(
            FailingSpi,
            Ads8688Config::with_internal_reference(ranges).unwrap(),
        );
        let cal = AxisCalibration::new(1.0, 0.0).unwrap();
        let mut inputs = Ads8688Inputs::new(
            adc,
            InputChannels {
                delta_f: Channel::Ch0,
                x: Channel::Ch1,
                y: Channel::Ch2,
            },
            DeltaFCalibration::new(1.0, 0.0).unwrap(),
            PositionCalibration::new(cal, cal),
        );
        assert_eq!(
            inputs.read_delta_f(),
            Err(ReadError::Converter(Error::Spi(ErrorKind::Other)))
        );
        assert_eq!(
            inputs.read_position(),
            Err(ReadError::Converter(Error::Spi(ErrorKind::Other)))
        );
    }
}

mod front_end {
    use super::*;
    use sqdm_hal::drivers::{ad5791, ads8688};
    use sqdm_hal::frontend::AnalogFrontEnd;

    fn one_sample<F: AnalogFrontEnd>(fe: &mut F, vb: f32) -> (f32, f32, f32) {
        let df = fe.read_delta_f().unwrap();
        let p = fe.read_position().unwrap();
        let written = fe.write_bias(vb).unwrap();
        (df, p.x_angstrom, written)
    }

    #[test]
    fn board_front_end_runs_one_sample() {
        let mut adc_spi = mock(vec![
            transfer(&[0xC0, 0, 0, 0], &[0, 0, 0, 0]),
            transfer(&[0xC4, 0, 0, 0], &[0, 0, 0x80, 0x00]),
            transfer(&[0xC8, 0, 0, 0], &[0, 0, 0x90, 0x00]),
            transfer(&[0xC0, 0, 0, 0], &[0, 0, 0x80, 0x00]),
        ]);
        let mut dac_spi = mock(vec![write(&[0x1F, 0xFF, 0xFF])]);

        let adc_config = ads8688::Ads8688Config::with_internal_reference(
            [ads8688::InputRange::PlusMinus2_5Vref; 8],
        )
        .unwrap();
        let cal = AxisCalibration::new(1.0, 0.0).unwrap();
        let inputs = ads8688::Ads8688Inputs::new(
            ads8688::Ads8688::new(adc_spi.clone(), adc_config),
            ads8688::InputChannels {
                delta_f: ads8688::Channel::Ch0,
                x: ads8688::Channel::Ch1,
                y: ads8688::Channel::Ch2,
            },
            DeltaFCalibration::new(2.0, 0.0).unwrap(),
            PositionCalibration::new(cal, cal),
        );
        let dac = ad5791::Ad5791::new(
            dac_spi.clone(),
            ad5791::Ad5791Config::new(10.0, -10.0).unwrap(),
        );
        let range = BiasRange::new(-10.0, 10.0, dac.scale()).unwrap();
        let mut fe = FrontEnd::new(inputs, ad5791::Ad5791Bias::new(dac, range).unwrap());

        let (delta_f, x, written) = one_sample(&mut fe, 10.0);
        assert_eq!(delta_f, 0.0);
        assert_close(x, 1.28);
        assert_eq!(written, 10.0);
        assert_eq!(fe.bias_range(), range);
        adc_spi.done();
        dac_spi.done();
    }
}
