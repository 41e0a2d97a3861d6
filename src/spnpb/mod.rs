//! SPNPB (placeholder while building).
