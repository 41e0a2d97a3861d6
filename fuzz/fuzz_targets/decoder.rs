//! Fuzzes the MyCobot frame decoder and the request/reply parsers on arbitrary bytes.
//!
//! The codec module is compiled in directly (it needs only std and thiserror), so the fuzz
//! build does not link the rest of gaze (libtorch).

#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "../../src/arm/mycobot/codec.rs"]
#[allow(dead_code)]
mod codec;

use codec::{Command, Decoder, Event, Reply};

fuzz_target!(|data: &[u8]| {
    // The first byte picks how the stream is split into reads, as a serial port would.
    let (chunk, stream) = match data.split_first() {
        Some((c, rest)) => ((*c as usize % 37) + 1, rest),
        None => return,
    };
    let mut d = Decoder::new();
    let mut accounted = 0usize;
    for part in stream.chunks(chunk) {
        d.push(part);
        while let Some(ev) = d.next_event() {
            match ev {
                Event::Frame(f) => {
                    assert!(f.payload.len() <= codec::MAX_PAYLOAD);
                    accounted += f.payload.len() + 5;
                    for expected in 0..=u8::MAX {
                        if let Ok(r) = Reply::decode(expected, &f) {
                            assert_eq!(r.to_frame(expected), f, "reply decode is not exact");
                        }
                    }
                    if let Ok(c) = Command::parse(&f) {
                        assert_eq!(c.to_frame(), f, "request parse is not exact");
                    }
                }
                Event::Skipped { bytes, .. } => {
                    assert!(bytes > 0);
                    accounted += bytes;
                }
            }
        }
        assert!(d.pending() <= codec::MAX_PENDING, "decoder buffered {} bytes", d.pending());
    }
    assert_eq!(accounted + d.pending(), stream.len());
});
