//! sqdm-core: the control core of scanning quantum dot microscopy.
#![no_std]
#![forbid(unsafe_code)]
