//! The robot side: serial capture through a real pseudo-terminal, and the whole chain.

mod capture;
mod pipeline;
