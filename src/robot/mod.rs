//! The robot side (docs/methods.md §I, the thesis's chapter 6 and Appendix D): a small
//! differential-drive robot (Pololu 3pi + mbed, two IR range sensors, XBee serial radio) whose
//! frames are captured over a serial port, localised offline by a UKF and an unscented RTS
//! smoother against a known line track, and mapped with its pose uncertainty.
//!
//! - [`frame`]: the binary serial frame (version 1) and its CRC.
//! - [`parser`]: the streaming frame parser (resynchronisation, loss and duplicate counters).
//! - [`capture`]: serial capture into an `.fmlog`, and reading the frames back.
//! - [`ukf`]: unscented Kalman filter, unscented RTS smoother, differential-drive motion (I.3, I.5).
//! - [`ir`]: the IR range sensor model, its calibration and noise fits (I.2).
//! - [`track`]: the known world: line track, marks, walls, nominal robot and IR parameters (I.4, Figs. 6.6, 6.9).
//! - [`localize`]: dead reckoning, UKF and URTS over a run's frames; IR readings as scans with pose covariance (I.5, I.6).
//! - [`sim`]: the robot simulator: a line-following 3pi on a [`track`], writing frames and truth (J.3).

pub mod capture;
pub mod frame;
pub mod ir;
pub mod localize;
pub mod parser;
pub mod sim;
pub mod track;
pub mod ukf;
