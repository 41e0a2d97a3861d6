//! Simulated camera (filled in by the foundation work).
