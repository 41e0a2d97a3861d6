//! What runs by itself on a schedule: watches ("tell me when …", `watches`) and patrols
//! (rounds of views, `patrols`).

pub mod patrols;
pub mod watches;
