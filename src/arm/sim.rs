//! Simulated low-rigidity arm (filled in by the foundation work).
