//! Views beyond one-shot looks: named presets ([`presets`]), the history "back" walks
//! ([`history`]), and privacy mode ([`privacy`]).

pub mod history;
pub mod presets;
pub mod privacy;

pub use history::*;
pub use presets::*;
pub use privacy::*;
