//! Converter drivers on [`embedded_hal::spi::SpiDevice`].
//!
//! Each chip gets its own module. Drivers own an `SpiDevice` (the chip select
//! is managed by the `SpiDevice` implementation, so several converters can
//! share one bus) and use 8-bit words; configure the bus for the SPI mode and
//! clock rate stated in each module's docs. Frames are big-endian, MSB first.
//!
//! * [`ad5791`]: Analog Devices AD5791, 20-bit precision DAC (bias output).
//! * [`ads8688`]: Texas Instruments ADS8688, 16-bit 8-channel SAR ADC
//!   (Δf and position inputs).

pub mod ad5791;
pub mod ads8688;
