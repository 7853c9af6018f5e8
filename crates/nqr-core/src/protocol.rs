//! The wire protocol between growers and seeders (`docs/protocol.md`, byte by byte).
//!
//! Pure encoding and decoding, no networking: every message starts with the same
//! 8-byte header, then the model version, then its body; integers and floats are
//! little-endian, strings a u8 length and UTF-8. Decoding never panics: a short,
//! long, unknown or mismatched message is a [`WireError`] the daemons log and count,
//! and so is one whose fields are out of range (a name that is no robot name, a float
//! that is not finite, a code size other than 16 or 128, a time outside 1970..3000,
//! more codes than any robot sends): what is decoded can be trusted as far as its form.

use crate::quant::Quant;

pub const MAGIC: [u8; 3] = *b"NQR";
pub const VERSION: u8 = 1;
/// Key-expression prefix; carries the protocol version so two versions never mix.
pub const PREFIX: &str = "nqr/v1";

/// What went wrong with a message off the wire.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("not an N-QR message (bad magic)")]
    Magic,
    #[error("protocol version {0}, this build speaks {VERSION}")]
    Version(u8),
    #[error("model version {got:?}, this robot runs {want:?}")]
    Model { got: String, want: String },
    #[error("unknown message kind {0}")]
    Kind(u8),
    #[error("expected a {want} message, got kind {got}")]
    Unexpected { want: &'static str, got: u8 },
    #[error("unknown code format {0}")]
    Format(u8),
    #[error("message ends early (at byte {0})")]
    Short(usize),
    #[error("{0} bytes left over after the message")]
    Long(usize),
    #[error("invalid UTF-8 in a name")]
    Utf8,
    /// A field out of range; `what` names the rule (also the daemons' counter).
    #[error("invalid {what}: {message}")]
    Invalid { what: &'static str, message: String },
}

impl WireError {
    /// A short stable name for the daemons' counters of dropped messages.
    pub fn reason(&self) -> &'static str {
        match self {
            WireError::Magic => "magic",
            WireError::Version(_) => "protocol_version",
            WireError::Model { .. } => "model_version",
            WireError::Kind(_) => "kind",
            WireError::Unexpected { .. } => "unexpected_kind",
            WireError::Format(_) => "format",
            WireError::Short(_) => "short",
            WireError::Long(_) => "long",
            WireError::Utf8 => "utf8",
            WireError::Invalid { what, .. } => what,
        }
    }
}

fn invalid(what: &'static str, message: String) -> WireError {
    WireError::Invalid { what, message }
}

/// Codes or code ids in one message, at most: a grower answers at most this many, and a
/// seeder asks for no more (the bound on what one message can make a robot hold).
pub const MAX_CODES: usize = 4096;
/// Code sizes on the wire: the policy's 16-d and 128-d codes.
pub const CODE_FLOATS: [u16; 2] = [16, 128];
/// Times on the wire are Unix milliseconds from 1970 to the year 3000.
pub const MAX_TIME_MS: i64 = 32_503_680_000_000;

/// A robot name as used in network keys and dataset paths: 1-32 of [A-Za-z0-9_-].
pub fn is_robot_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 32
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

fn robot(name: String) -> Result<String, WireError> {
    if is_robot_name(&name) {
        Ok(name)
    } else {
        Err(invalid("name", format!("{name:?} is not a robot name")))
    }
}

fn time(ms: i64) -> Result<i64, WireError> {
    if (0..=MAX_TIME_MS).contains(&ms) {
        Ok(ms)
    } else {
        Err(invalid(
            "time",
            format!("{ms} ms is not a time from 1970 to 3000"),
        ))
    }
}

fn finite(x: f32) -> Result<f32, WireError> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(invalid("float", format!("{x} is not finite")))
    }
}

fn count(n: usize) -> Result<usize, WireError> {
    if n <= MAX_CODES {
        Ok(n)
    } else {
        Err(invalid("count", format!("{n} codes, at most {MAX_CODES}")))
    }
}

fn code_id(id: CodeId) -> Result<CodeId, WireError> {
    if CODE_FLOATS.contains(&id.floats) {
        Ok(id)
    } else {
        Err(invalid("floats", format!("a code of {} floats", id.floats)))
    }
}

/// Message kinds (header byte 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Announce = 1,
    Codes = 2,
    Request = 3,
    Decision = 4,
    Growth = 5,
}

impl Kind {
    fn from_u8(b: u8) -> Result<Self, WireError> {
        Ok(match b {
            1 => Kind::Announce,
            2 => Kind::Codes,
            3 => Kind::Request,
            4 => Kind::Decision,
            5 => Kind::Growth,
            k => return Err(WireError::Kind(k)),
        })
    }
    fn name(self) -> &'static str {
        match self {
            Kind::Announce => "announce",
            Kind::Codes => "codes",
            Kind::Request => "request",
            Kind::Decision => "decision",
            Kind::Growth => "growth",
        }
    }
}

fn quant_id(q: Quant) -> u8 {
    match q {
        Quant::F32 => 0,
        Quant::F16 => 1,
        Quant::Int8 => 2,
    }
}

fn quant_from(b: u8) -> Result<Quant, WireError> {
    Ok(match b {
        0 => Quant::F32,
        1 => Quant::F16,
        2 => Quant::Int8,
        f => return Err(WireError::Format(f)),
    })
}

/// One raft of a bench capture, as its grower found it.
#[derive(Debug, Clone, PartialEq)]
pub struct RaftInfo {
    /// Position on the bench (0-based, row-major by image position).
    pub slot: u8,
    /// Inlier share of the fitted grid, 0..1 (the alignment's confidence).
    pub score: f32,
    /// Raft centre in raw image pixels.
    pub centre: [f32; 2],
}

/// A grower's bench capture: which rafts it holds (accepted fits only).
#[derive(Debug, Clone, PartialEq)]
pub struct Announce {
    pub grower: String,
    pub capture: u32,
    /// Capture time, Unix milliseconds.
    pub captured_ms: i64,
    pub rafts: Vec<RaftInfo>,
}

/// Which code: a raft of a capture, a pass, a size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CodeId {
    pub slot: u8,
    pub capture: u32,
    pub pass: u16,
    pub floats: u16,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Codes {
    pub grower: String,
    pub format: Quant,
    pub codes: Vec<(CodeId, Vec<f32>)>,
}

/// A seeder asks a grower for these codes (the answer is a [`Codes`] message).
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    pub seeder: String,
    pub grower: String,
    pub format: Quant,
    pub wanted: Vec<CodeId>,
}

/// Which grow raft a seeding raft became, or that none could be told.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub seeder: String,
    pub raft: String,
    pub seeded_ms: i64,
    /// None: no match (the reason is in the seeder's log and database).
    pub matched: Option<Match>,
    pub decided_ms: i64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Match {
    pub grower: String,
    pub slot: u8,
    pub capture: u32,
    pub turned: bool,
    pub distance: f32,
    pub margin: f32,
    pub passes: u16,
}

/// A grow raft's growth h(t) at one capture: per cell, per 5 x 5 sub-patch, the share
/// of the cumulative foreground mask, quantized to u8 (share x 255).
#[derive(Debug, Clone, PartialEq)]
pub struct Growth {
    pub grower: String,
    pub slot: u8,
    pub capture: u32,
    pub captured_ms: i64,
    /// cells x 25 values, cell-major, sub-patch (i, j) at i * 5 + j.
    pub shares: Vec<u8>,
}

impl Growth {
    /// The shares must be a whole grid of `cells` cells (its 5 x 5 sub-patches each).
    pub fn check_grid(&self, cells: usize) -> Result<(), WireError> {
        if self.shares.len() == cells * 25 {
            Ok(())
        } else {
            Err(invalid(
                "shares",
                format!("{} shares for a grid of {cells} cells", self.shares.len()),
            ))
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    Announce(Announce),
    Codes(Codes),
    Request(Request),
    Decision(Decision),
    Growth(Growth),
}

// ---- writing -------------------------------------------------------------------------

struct Writer(Vec<u8>);

impl Writer {
    fn new(kind: Kind, format: u8, model: &str) -> Self {
        let mut w = Writer(Vec::with_capacity(64));
        w.0.extend_from_slice(&MAGIC);
        w.0.extend_from_slice(&[VERSION, kind as u8, format, 0, 0]);
        w.str(model);
        w
    }
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn i64(&mut self, v: i64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    /// Names longer than 255 bytes are cut (at a character boundary).
    fn str(&mut self, s: &str) {
        let mut end = s.len().min(255);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.u8(end as u8);
        self.0.extend_from_slice(&s.as_bytes()[..end]);
    }
    fn id(&mut self, c: &CodeId) {
        self.u8(c.slot);
        self.u32(c.capture);
        self.u16(c.pass);
        self.u16(c.floats);
    }
}

impl Message {
    pub fn kind(&self) -> Kind {
        match self {
            Message::Announce(_) => Kind::Announce,
            Message::Codes(_) => Kind::Codes,
            Message::Request(_) => Kind::Request,
            Message::Decision(_) => Kind::Decision,
            Message::Growth(_) => Kind::Growth,
        }
    }

    /// The bytes of this message, stamped with the sender's model version.
    pub fn encode(&self, model: &str) -> Vec<u8> {
        match self {
            Message::Announce(a) => {
                let mut w = Writer::new(Kind::Announce, 0, model);
                w.str(&a.grower);
                w.u32(a.capture);
                w.i64(a.captured_ms);
                w.u8(a.rafts.len().min(255) as u8);
                for r in a.rafts.iter().take(255) {
                    w.u8(r.slot);
                    w.f32(r.score);
                    w.f32(r.centre[0]);
                    w.f32(r.centre[1]);
                }
                w.0
            }
            Message::Codes(c) => {
                let mut w = Writer::new(Kind::Codes, quant_id(c.format), model);
                w.str(&c.grower);
                w.u16(c.codes.len().min(65535) as u16);
                for (id, v) in c.codes.iter().take(65535) {
                    let id = CodeId {
                        floats: v.len() as u16,
                        ..*id
                    };
                    w.id(&id);
                    w.0.extend_from_slice(&c.format.encode(v));
                }
                w.0
            }
            Message::Request(r) => {
                let mut w = Writer::new(Kind::Request, quant_id(r.format), model);
                w.str(&r.seeder);
                w.str(&r.grower);
                w.u16(r.wanted.len().min(65535) as u16);
                for id in r.wanted.iter().take(65535) {
                    w.id(id);
                }
                w.0
            }
            Message::Growth(g) => {
                let mut w = Writer::new(Kind::Growth, 0, model);
                w.str(&g.grower);
                w.u8(g.slot);
                w.u32(g.capture);
                w.i64(g.captured_ms);
                w.u16(g.shares.len().min(65535) as u16);
                w.0.extend_from_slice(&g.shares[..g.shares.len().min(65535)]);
                w.0
            }
            Message::Decision(d) => {
                let mut w = Writer::new(Kind::Decision, 0, model);
                w.str(&d.seeder);
                w.str(&d.raft);
                w.i64(d.seeded_ms);
                w.i64(d.decided_ms);
                match &d.matched {
                    None => w.u8(0),
                    Some(m) => {
                        w.u8(1);
                        w.str(&m.grower);
                        w.u8(m.slot);
                        w.u32(m.capture);
                        w.u8(u8::from(m.turned));
                        w.f32(m.distance);
                        w.f32(m.margin);
                        w.u16(m.passes);
                    }
                }
                w.0
            }
        }
    }
}

// ---- reading -------------------------------------------------------------------------

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let end = self.at.checked_add(n).ok_or(WireError::Short(self.at))?;
        let s = self.b.get(self.at..end).ok_or(WireError::Short(self.at))?;
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, WireError> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> Result<u32, WireError> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn i64(&mut self) -> Result<i64, WireError> {
        let s = self.take(8)?;
        Ok(i64::from_le_bytes(s.try_into().expect("8 bytes")))
    }
    fn f32(&mut self) -> Result<f32, WireError> {
        let s = self.take(4)?;
        Ok(f32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn str(&mut self) -> Result<String, WireError> {
        let n = self.u8()? as usize;
        let s = self.take(n)?;
        String::from_utf8(s.to_vec()).map_err(|_| WireError::Utf8)
    }
    fn id(&mut self) -> Result<CodeId, WireError> {
        Ok(CodeId {
            slot: self.u8()?,
            capture: self.u32()?,
            pass: self.u16()?,
            floats: self.u16()?,
        })
    }
}

/// The header of a message: kind, code format byte, model version.
pub fn peek(bytes: &[u8]) -> Result<(Kind, u8, String), WireError> {
    let mut r = Reader { b: bytes, at: 0 };
    if r.take(3)? != MAGIC {
        return Err(WireError::Magic);
    }
    let v = r.u8()?;
    if v != VERSION {
        return Err(WireError::Version(v));
    }
    let kind = Kind::from_u8(r.u8()?)?;
    let format = r.u8()?;
    r.take(2)?;
    Ok((kind, format, r.str()?))
}

/// Decode a message; its model version must be `model` (mixing models gives wrong answers).
pub fn decode(bytes: &[u8], model: &str) -> Result<Message, WireError> {
    let (kind, format, got) = peek(bytes)?;
    if got != model {
        return Err(WireError::Model {
            got,
            want: model.to_string(),
        });
    }
    let mut r = Reader {
        b: bytes,
        at: 8 + 1 + got.len(),
    };
    let msg = match kind {
        Kind::Announce => {
            let grower = robot(r.str()?)?;
            let capture = r.u32()?;
            let captured_ms = time(r.i64()?)?;
            let n = r.u8()?;
            let mut rafts = Vec::with_capacity(n as usize);
            for _ in 0..n {
                let slot = r.u8()?;
                let score = finite(r.f32()?)?;
                if !(0.0..=1.0).contains(&score) {
                    return Err(invalid("float", format!("a fit score of {score}")));
                }
                let centre = [finite(r.f32()?)?, finite(r.f32()?)?];
                if rafts.iter().any(|x: &RaftInfo| x.slot == slot) {
                    return Err(invalid("slot", format!("slot {slot} announced twice")));
                }
                rafts.push(RaftInfo {
                    slot,
                    score,
                    centre,
                });
            }
            Message::Announce(Announce {
                grower,
                capture,
                captured_ms,
                rafts,
            })
        }
        Kind::Codes => {
            let format = quant_from(format)?;
            let grower = robot(r.str()?)?;
            let n = count(r.u16()? as usize)?;
            let mut codes = Vec::with_capacity(n);
            for _ in 0..n {
                let id = code_id(r.id()?)?;
                let raw = r.take(id.floats as usize * format.bytes_per_float())?;
                let v = format.decode(raw).expect("whole floats");
                if !v.iter().all(|x| x.is_finite()) {
                    return Err(invalid("float", "a code with a non-finite value".into()));
                }
                codes.push((id, v));
            }
            Message::Codes(Codes {
                grower,
                format,
                codes,
            })
        }
        Kind::Request => {
            let format = quant_from(format)?;
            let seeder = robot(r.str()?)?;
            let grower = robot(r.str()?)?;
            let n = count(r.u16()? as usize)?;
            let mut wanted = Vec::with_capacity(n);
            for _ in 0..n {
                wanted.push(code_id(r.id()?)?);
            }
            Message::Request(Request {
                seeder,
                grower,
                format,
                wanted,
            })
        }
        Kind::Growth => {
            let grower = robot(r.str()?)?;
            let slot = r.u8()?;
            let capture = r.u32()?;
            let captured_ms = time(r.i64()?)?;
            // The grid is the receiver's to check (it knows its models' grid):
            // [`Growth::check_grid`].
            let n = r.u16()? as usize;
            let shares = r.take(n)?.to_vec();
            Message::Growth(Growth {
                grower,
                slot,
                capture,
                captured_ms,
                shares,
            })
        }
        Kind::Decision => {
            let seeder = robot(r.str()?)?;
            let raft = r.str()?;
            if raft.is_empty() || raft.chars().any(char::is_control) {
                return Err(invalid("name", format!("raft name {raft:?}")));
            }
            let seeded_ms = time(r.i64()?)?;
            let decided_ms = time(r.i64()?)?;
            let matched = match r.u8()? {
                0 => None,
                1 => Some(Match {
                    grower: robot(r.str()?)?,
                    slot: r.u8()?,
                    capture: r.u32()?,
                    turned: match r.u8()? {
                        0 => false,
                        1 => true,
                        b => return Err(invalid("flag", format!("turned flag {b}"))),
                    },
                    distance: finite(r.f32()?)?,
                    // One candidate left: an infinite margin is a real decision.
                    margin: Some(r.f32()?)
                        .filter(|m| !m.is_nan() && *m >= 0.0)
                        .ok_or_else(|| invalid("float", "a NaN or negative margin".into()))?,
                    passes: r.u16()?,
                }),
                b => return Err(invalid("flag", format!("match flag {b}"))),
            };
            Message::Decision(Decision {
                seeder,
                raft,
                seeded_ms,
                matched,
                decided_ms,
            })
        }
    };
    if r.at != bytes.len() {
        return Err(WireError::Long(bytes.len() - r.at));
    }
    Ok(msg)
}

/// Decode and insist on one kind.
pub fn expect(bytes: &[u8], model: &str, want: Kind) -> Result<Message, WireError> {
    let m = decode(bytes, model)?;
    if m.kind() != want {
        return Err(WireError::Unexpected {
            want: want.name(),
            got: m.kind() as u8,
        });
    }
    Ok(m)
}

/// Key expressions (all under [`PREFIX`]).
pub mod keys {
    use super::PREFIX;

    /// A grower's bench captures (put), and the latest of them (queryable).
    pub fn announce(grower: &str) -> String {
        format!("{PREFIX}/announce/{grower}")
    }
    /// A grower's first-pass codes, put with each capture.
    pub fn codes(grower: &str) -> String {
        format!("{PREFIX}/codes/{grower}")
    }
    /// A grower's queryable for further passes and earlier codes (get with a Request).
    pub fn request(grower: &str) -> String {
        format!("{PREFIX}/request/{grower}")
    }
    /// A grower's growth series, one message per raft and capture.
    pub fn growth(grower: &str) -> String {
        format!("{PREFIX}/growth/{grower}")
    }
    /// A seeder's decision about one of its rafts (put; the seeder's queryable too).
    pub fn decision(seeder: &str, raft: &str) -> String {
        format!(
            "{PREFIX}/decision/{seeder}/{}",
            raft.replace(['/', '*', '$', '#', '?'], "_")
        )
    }
    pub const ALL_ANNOUNCE: &str = "nqr/v1/announce/*";
    pub const ALL_CODES: &str = "nqr/v1/codes/*";
    pub const ALL_DECISIONS: &str = "nqr/v1/decision/**";
    pub const ALL_GROWTH: &str = "nqr/v1/growth/*";
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> Vec<Message> {
        vec![
            Message::Announce(Announce {
                grower: "G007".into(),
                capture: 3,
                captured_ms: 1_765_000_000_000,
                rafts: vec![RaftInfo {
                    slot: 4,
                    score: 0.93,
                    centre: [612.5, 301.0],
                }],
            }),
            Message::Codes(Codes {
                grower: "G007".into(),
                format: Quant::Int8,
                codes: vec![(
                    CodeId {
                        slot: 4,
                        capture: 3,
                        pass: 0,
                        floats: 16,
                    },
                    [0.5, -1.0].into_iter().chain([0.0; 14]).collect(),
                )],
            }),
            Message::Request(Request {
                seeder: "S00".into(),
                grower: "G007".into(),
                format: Quant::F16,
                wanted: vec![CodeId {
                    slot: 4,
                    capture: 3,
                    pass: 11,
                    floats: 128,
                }],
            }),
            Message::Growth(Growth {
                grower: "G007".into(),
                slot: 4,
                capture: 3,
                captured_ms: 7,
                shares: vec![0, 128, 255],
            }),
            Message::Decision(Decision {
                seeder: "S00".into(),
                raft: "S00/000012".into(),
                seeded_ms: 1,
                decided_ms: 2,
                matched: Some(Match {
                    grower: "G007".into(),
                    slot: 4,
                    capture: 3,
                    turned: true,
                    distance: 0.21,
                    margin: 0.34,
                    passes: 2,
                }),
            }),
        ]
    }

    #[test]
    fn messages_round_trip() {
        for m in samples() {
            let b = m.encode("nqr-0.2");
            let back = decode(&b, "nqr-0.2").unwrap();
            match (&m, &back) {
                (Message::Codes(a), Message::Codes(b)) => {
                    assert_eq!(a.codes[0].0, b.codes[0].0);
                    assert!((b.codes[0].1[0] - 0.5).abs() < 0.005);
                }
                _ => assert_eq!(m, back),
            }
        }
    }

    /// The example in docs/protocol.md, byte for byte.
    #[test]
    fn the_documented_example_is_what_is_sent() {
        let a = Message::Announce(Announce {
            grower: "G007".into(),
            capture: 3,
            captured_ms: 1_765_000_000_000,
            rafts: vec![RaftInfo {
                slot: 4,
                score: 0.5,
                centre: [612.5, 301.0],
            }],
        });
        let hex: Vec<String> = a
            .encode("nqr-0.2")
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let doc = include_str!("../../../docs/protocol.md");
        let block = doc.split("```").nth(1).expect("the example block");
        let want: Vec<&str> = block
            .lines()
            .flat_map(|l| l.split("   ").next().unwrap_or("").split_whitespace())
            .collect();
        assert_eq!(hex, want);
    }

    #[test]
    fn every_truncation_and_extension_is_an_error() {
        for m in samples() {
            let b = m.encode("nqr-0.2");
            for n in 0..b.len() {
                assert!(decode(&b[..n], "nqr-0.2").is_err(), "{m:?} cut at {n}");
            }
            let mut long = b.clone();
            long.push(0);
            assert_eq!(decode(&long, "nqr-0.2"), Err(WireError::Long(1)));
        }
    }

    #[test]
    fn another_model_or_protocol_version_is_refused() {
        let b = samples()[0].encode("nqr-0.1");
        assert!(matches!(
            decode(&b, "nqr-0.2"),
            Err(WireError::Model { .. })
        ));
        let mut v = samples()[0].encode("nqr-0.2");
        v[3] = 2;
        assert_eq!(decode(&v, "nqr-0.2"), Err(WireError::Version(2)));
        assert_eq!(decode(b"XYZ", "nqr-0.2"), Err(WireError::Magic));
        assert_eq!(
            expect(&samples()[1].encode("m"), "m", Kind::Announce),
            Err(WireError::Unexpected {
                want: "announce",
                got: 2
            })
        );
    }

    #[test]
    fn out_of_range_fields_are_refused_with_their_reason() {
        let m = "m";
        let reason = |msg: Message| decode(&msg.encode(m), m).unwrap_err().reason();
        let Message::Announce(a) = samples()[0].clone() else {
            unreachable!()
        };
        for name in ["**", "", "G/1", "a-name-longer-than-thirty-two-chars"] {
            let bad = Announce {
                grower: name.into(),
                ..a.clone()
            };
            assert_eq!(reason(Message::Announce(bad)), "name", "{name:?}");
        }
        for ms in [i64::MIN, -1, MAX_TIME_MS + 1] {
            let bad = Announce {
                captured_ms: ms,
                ..a.clone()
            };
            assert_eq!(reason(Message::Announce(bad)), "time");
        }
        let mut bad = a.clone();
        bad.rafts[0].score = f32::NAN;
        assert_eq!(reason(Message::Announce(bad)), "float");
        let mut bad = a.clone();
        bad.rafts[0].centre[1] = f32::INFINITY;
        assert_eq!(reason(Message::Announce(bad)), "float");
        let mut bad = a.clone();
        bad.rafts.push(bad.rafts[0].clone());
        assert_eq!(reason(Message::Announce(bad)), "slot");
        let Message::Codes(c) = samples()[1].clone() else {
            unreachable!()
        };
        let id = c.codes[0].0;
        let two = Codes {
            codes: vec![(CodeId { floats: 2, ..id }, vec![0.5, -1.0])],
            ..c.clone()
        };
        assert_eq!(reason(Message::Codes(two)), "floats");
        let mut big = c.clone();
        big.format = Quant::F32;
        big.codes = vec![(id, vec![0.5; 16]); MAX_CODES + 1];
        assert_eq!(reason(Message::Codes(big.clone())), "count");
        big.codes.truncate(MAX_CODES);
        assert!(decode(&Message::Codes(big.clone()).encode(m), m).is_ok());
        big.codes = vec![(id, vec![f32::NAN; 16])];
        assert_eq!(reason(Message::Codes(big)), "float");
        let Message::Decision(d) = samples()[4].clone() else {
            unreachable!()
        };
        let mut bad = d.clone();
        bad.matched.as_mut().unwrap().distance = f32::NAN;
        assert_eq!(reason(Message::Decision(bad)), "float");
        let mut one = d.clone();
        one.matched.as_mut().unwrap().margin = f32::INFINITY;
        assert!(decode(&Message::Decision(one).encode(m), m).is_ok());
        let g = Growth {
            grower: "G1".into(),
            slot: 0,
            capture: 0,
            captured_ms: 0,
            shares: vec![0; 96 * 25],
        };
        assert!(g.check_grid(96).is_ok());
        assert_eq!(g.check_grid(72).unwrap_err().reason(), "shares");
    }

    /// The fuzzer's seed corpus (fuzz/corpus/decode, written from docs/protocol.md) is
    /// one valid message of each kind, so the fuzzer starts inside the format.
    #[test]
    fn the_fuzz_seed_corpus_decodes() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../fuzz/corpus/decode");
        let mut kinds = std::collections::BTreeSet::new();
        for name in [
            "announce", "codes", "request", "decision", "no_match", "growth",
        ] {
            let b = std::fs::read(format!("{dir}/{name}")).unwrap();
            let m = decode(&b, "nqr-0.2").unwrap_or_else(|e| panic!("{name}: {e}"));
            kinds.insert(m.kind() as u8);
        }
        assert_eq!(kinds.len(), 5);
    }

    mod props {
        use super::super::*;
        use proptest::prelude::*;

        fn name() -> impl Strategy<Value = String> {
            "[A-Za-z0-9_-]{1,32}"
        }
        fn ms() -> impl Strategy<Value = i64> {
            0..=MAX_TIME_MS
        }
        fn id() -> impl Strategy<Value = CodeId> {
            (
                any::<u8>(),
                any::<u32>(),
                any::<u16>(),
                prop::sample::select(&CODE_FLOATS[..]),
            )
                .prop_map(|(slot, capture, pass, floats)| CodeId {
                    slot,
                    capture,
                    pass,
                    floats,
                })
        }
        fn quant() -> impl Strategy<Value = Quant> {
            prop::sample::select(&Quant::ALL[..])
        }

        fn message() -> impl Strategy<Value = Message> {
            let announce = (
                name(),
                any::<u32>(),
                ms(),
                prop::collection::btree_map(
                    any::<u8>(),
                    (0.0f32..=1.0, -1e6f32..1e6, -1e6f32..1e6),
                    0..20,
                ),
            )
                .prop_map(|(grower, capture, captured_ms, rafts)| {
                    Message::Announce(Announce {
                        grower,
                        capture,
                        captured_ms,
                        rafts: rafts
                            .into_iter()
                            .map(|(slot, (score, x, y))| RaftInfo {
                                slot,
                                score,
                                centre: [x, y],
                            })
                            .collect(),
                    })
                });
            let codes = (
                name(),
                quant(),
                prop::collection::vec((id(), -1.0f32..1.0), 0..6),
            )
                .prop_map(|(grower, format, codes)| {
                    let codes = codes
                        .into_iter()
                        .map(|(id, x)| (id, vec![x; id.floats as usize]))
                        .collect();
                    Message::Codes(Codes {
                        grower,
                        format,
                        codes,
                    })
                });
            let request = (name(), name(), quant(), prop::collection::vec(id(), 0..40)).prop_map(
                |(seeder, grower, format, wanted)| {
                    Message::Request(Request {
                        seeder,
                        grower,
                        format,
                        wanted,
                    })
                },
            );
            let growth = (
                name(),
                any::<u8>(),
                any::<u32>(),
                ms(),
                prop::collection::vec(any::<u8>(), 0..3000),
            )
                .prop_map(|(grower, slot, capture, captured_ms, shares)| {
                    Message::Growth(Growth {
                        grower,
                        slot,
                        capture,
                        captured_ms,
                        shares,
                    })
                });
            let matched = (
                name(),
                any::<u8>(),
                any::<u32>(),
                any::<bool>(),
                0.0f32..10.0,
                prop_oneof![0.0f32..10.0, Just(f32::INFINITY)],
                any::<u16>(),
            )
                .prop_map(
                    |(grower, slot, capture, turned, distance, margin, passes)| Match {
                        grower,
                        slot,
                        capture,
                        turned,
                        distance,
                        margin,
                        passes,
                    },
                );
            let decision = (
                name(),
                "[A-Za-z0-9_/.-]{1,64}",
                ms(),
                ms(),
                prop::option::of(matched),
            )
                .prop_map(|(seeder, raft, seeded_ms, decided_ms, matched)| {
                    Message::Decision(Decision {
                        seeder,
                        raft,
                        seeded_ms,
                        matched,
                        decided_ms,
                    })
                });
            prop_oneof![announce, codes, request, growth, decision]
        }

        proptest! {
            /// Every message of every kind comes back as sent (codes within their format's step).
            #[test]
            fn every_kind_round_trips(m in message(), model in "[a-z0-9.-]{0,20}") {
                let back = decode(&m.encode(&model), &model).unwrap();
                match (&m, &back) {
                    (Message::Codes(a), Message::Codes(b)) => {
                        prop_assert_eq!(&a.grower, &b.grower);
                        prop_assert_eq!(a.codes.len(), b.codes.len());
                        for ((ia, va), (ib, vb)) in a.codes.iter().zip(&b.codes) {
                            prop_assert_eq!(ia, ib);
                            for (x, y) in va.iter().zip(vb) {
                                prop_assert!((x - y).abs() <= 0.01, "{} vs {}", x, y);
                            }
                        }
                    }
                    _ => prop_assert_eq!(&m, &back),
                }
            }

            /// Any bytes at all: an error or a message, never a panic.
            #[test]
            fn arbitrary_bytes_never_panic(b in prop::collection::vec(any::<u8>(), 0..400)) {
                let _ = decode(&b, "m");
            }

            /// A real message with one byte changed: still no panic, and what decodes is in range.
            #[test]
            fn mutated_messages_decode_in_range(m in message(), at in any::<prop::sample::Index>(), v in any::<u8>()) {
                let mut b = m.encode("m");
                let i = at.index(b.len());
                b[i] = v;
                if let Ok(Message::Announce(a)) = decode(&b, "m") {
                    prop_assert!(is_robot_name(&a.grower) && (0..=MAX_TIME_MS).contains(&a.captured_ms));
                }
            }
        }
    }
}
