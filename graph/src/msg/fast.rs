//! The two bodies a control loop sends at its rate, `state` and `wave`,
//! encoded and decoded by hand: byte for byte what bincode's standard
//! configuration writes through serde (integers as varints: up to 250 in
//! one byte, then a marker byte 251/252/253 and 2/4/8 little-endian bytes;
//! `u8` raw; `f64` as 8 little-endian bytes; a string or a vector as its
//! length, then its items; an enum as its variant's index, then its
//! fields), without serde's visitor per field and, decoding into the
//! envelope of the previous message, without allocating.
//!
//! Anything else (another body, and every message that is not a valid
//! state or wave envelope in the canonical encoding) is left to the serde
//! path, which decodes it or says why not: this module never decides that
//! a message is wrong, so its errors are exactly the serde path's.

use super::{Body, Envelope, MAGIC, MAX_MESSAGE_BYTES, SCHEMA_VERSION};

/// Variant indices in [`Body`]'s declaration order.
const STATE: u64 = 0;
const WAVE: u64 = 1;

fn put_varint(buf: &mut Vec<u8>, v: u64) {
    if v <= 250 {
        buf.push(v as u8);
    } else if v <= u64::from(u16::MAX) {
        buf.push(251);
        buf.extend_from_slice(&(v as u16).to_le_bytes());
    } else if v <= u64::from(u32::MAX) {
        buf.push(252);
        buf.extend_from_slice(&(v as u32).to_le_bytes());
    } else {
        buf.push(253);
        buf.extend_from_slice(&v.to_le_bytes());
    }
}

fn put_f64s(buf: &mut Vec<u8>, xs: &[f64]) {
    put_varint(buf, xs.len() as u64);
    for x in xs {
        buf.extend_from_slice(&x.to_le_bytes());
    }
}

/// Encode `env` into `buf` (cleared first) if its body is a state or a
/// wave; `false`, `buf` untouched, otherwise.
pub(super) fn encode(env: &Envelope, buf: &mut Vec<u8>) -> bool {
    let variant = match env.body {
        Body::State { .. } => STATE,
        Body::Wave { .. } => WAVE,
        _ => return false,
    };
    buf.clear();
    buf.extend_from_slice(&env.magic);
    put_varint(buf, u64::from(env.version));
    put_varint(buf, u64::from(env.run));
    put_varint(buf, env.seq);
    put_varint(buf, env.sender.len() as u64);
    buf.extend_from_slice(env.sender.as_bytes());
    buf.extend_from_slice(&env.stamp.to_le_bytes());
    buf.extend_from_slice(&env.due.to_le_bytes());
    buf.push(env.hops);
    put_varint(buf, variant);
    match &env.body {
        Body::State {
            q,
            qd,
            w,
            b,
            f,
            e,
            line,
        } => {
            for v in [q, qd, w, b, f] {
                put_f64s(buf, v);
            }
            buf.extend_from_slice(&e.to_le_bytes());
            put_f64s(buf, line);
        }
        Body::Wave { w, b, q_hat, e } => {
            for v in [w, b, q_hat] {
                put_f64s(buf, v);
            }
            buf.extend_from_slice(&e.to_le_bytes());
        }
        _ => unreachable!("matched above"),
    }
    true
}

/// A cursor over the bytes; every read is `None` past the end or where
/// the encoding is not the canonical one.
///
/// `claimed` keeps bincode's count against its limit (`msg::cfg`,
/// [`MAX_MESSAGE_BYTES`]): serde's path charges each value it reads at its
/// size in memory (a `u8` 1, a `u16` 2, a `u32` or an enum's index 4, a
/// `u64`, a length or an `f64` 8, a string its bytes), not at its size on
/// the wire, and refuses a message once the sum passes the limit; so does
/// this one, by leaving it to serde.
struct Rd<'a> {
    b: &'a [u8],
    at: usize,
    claimed: usize,
}

impl<'a> Rd<'a> {
    fn claim(&mut self, n: usize) -> Option<()> {
        self.claimed = self.claimed.checked_add(n)?;
        (self.claimed <= MAX_MESSAGE_BYTES).then_some(())
    }
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(s)
    }
    fn u8(&mut self) -> Option<u8> {
        Some(self.take(1)?[0])
    }
    /// A varint in its shortest form (a longer one is left to serde).
    fn varint(&mut self) -> Option<u64> {
        match self.u8()? {
            x @ 0..=250 => Some(u64::from(x)),
            251 => {
                let v = u64::from(u16::from_le_bytes(self.take(2)?.try_into().ok()?));
                (v > 250).then_some(v)
            }
            252 => {
                let v = u64::from(u32::from_le_bytes(self.take(4)?.try_into().ok()?));
                (v > u64::from(u16::MAX)).then_some(v)
            }
            253 => {
                let v = u64::from_le_bytes(self.take(8)?.try_into().ok()?);
                (v > u64::from(u32::MAX)).then_some(v)
            }
            _ => None,
        }
    }
    fn f64(&mut self) -> Option<f64> {
        self.claim(8)?;
        let x = f64::from_le_bytes(self.take(8)?.try_into().ok()?);
        x.is_finite().then_some(x)
    }
    /// A vector of finite numbers into `v` (its buffer reused).
    fn f64s_into(&mut self, v: &mut Vec<f64>) -> Option<()> {
        let n = usize::try_from(self.varint()?).ok()?;
        self.claim(8)?;
        self.claim(n.checked_mul(8)?)?;
        let bytes = self.take(n.checked_mul(8)?)?;
        v.clear();
        v.reserve(n);
        for c in bytes.chunks_exact(8) {
            let x = f64::from_le_bytes(c.try_into().ok()?);
            if !x.is_finite() {
                return None;
            }
            v.push(x);
        }
        Some(())
    }
}

/// Decode a state or wave envelope into `env`, reusing its sender (when
/// the same) and its body's vectors (when the same kind of body). `false`
/// for anything else, and then `env` may be half written: the caller
/// decodes through serde and replaces it.
pub(super) fn decode_into(bytes: &[u8], env: &mut Envelope) -> bool {
    decode_into_opt(bytes, env).is_some()
}

fn decode_into_opt(bytes: &[u8], env: &mut Envelope) -> Option<()> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return None;
    }
    let mut r = Rd {
        b: bytes,
        at: 0,
        claimed: 0,
    };
    // magic 4 x u8, version u16, run u32, seq u64
    r.claim(4 + 2 + 4 + 8)?;
    if r.take(4)? != MAGIC {
        return None;
    }
    if r.varint()? != u64::from(SCHEMA_VERSION) {
        return None;
    }
    let run = u32::try_from(r.varint()?).ok()?;
    let seq = r.varint()?;
    let n = usize::try_from(r.varint()?).ok()?;
    r.claim(8)?;
    r.claim(n)?;
    let sender = std::str::from_utf8(r.take(n)?).ok()?;
    let stamp = r.f64()?;
    let due = r.f64()?;
    // hops u8, the body's variant index u32
    r.claim(1 + 4)?;
    let hops = r.u8()?;
    let variant = r.varint()?;
    match variant {
        STATE => {
            if !matches!(env.body, Body::State { .. }) {
                env.body = Body::State {
                    q: Vec::new(),
                    qd: Vec::new(),
                    w: Vec::new(),
                    b: Vec::new(),
                    f: Vec::new(),
                    e: 0.0,
                    line: Vec::new(),
                };
            }
            let Body::State {
                q,
                qd,
                w,
                b,
                f,
                e,
                line,
            } = &mut env.body
            else {
                unreachable!("set above")
            };
            for v in [q, qd, w, b, f] {
                r.f64s_into(v)?;
            }
            *e = r.f64()?;
            r.f64s_into(line)?;
        }
        WAVE => {
            if !matches!(env.body, Body::Wave { .. }) {
                env.body = Body::Wave {
                    w: Vec::new(),
                    b: Vec::new(),
                    q_hat: Vec::new(),
                    e: 0.0,
                };
            }
            let Body::Wave { w, b, q_hat, e } = &mut env.body else {
                unreachable!("set above")
            };
            for v in [w, b, q_hat] {
                r.f64s_into(v)?;
            }
            *e = r.f64()?;
        }
        _ => return None,
    }
    if r.at != bytes.len() {
        return None;
    }
    env.magic = MAGIC;
    env.version = SCHEMA_VERSION;
    env.run = run;
    env.seq = seq;
    if &*env.sender != sender {
        env.sender = sender.into();
    }
    env.stamp = stamp;
    env.due = due;
    env.hops = hops;
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic stream of numbers for the cases below.
    struct Mix(u64);
    impl Mix {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
        fn vec(&mut self) -> Vec<f64> {
            // lengths around the one-byte varint limit too
            let n = [0, 1, 2, 3, 6, 250, 251, 300][self.below(8) as usize];
            (0..n)
                .map(|_| (self.next() as i64 as f64) * 1e-15)
                .collect()
        }
        /// Integers at every varint boundary.
        fn int(&mut self) -> u64 {
            let edges = [
                0,
                1,
                250,
                251,
                65_535,
                65_536,
                u64::from(u32::MAX),
                u64::from(u32::MAX) + 1,
                u64::MAX,
            ];
            if self.below(2) == 0 {
                edges[self.below(edges.len() as u64) as usize]
            } else {
                self.next() >> self.below(64)
            }
        }
    }

    fn envelopes() -> Vec<Envelope> {
        let mut m = Mix(7);
        let mut out = Vec::new();
        for i in 0..400 {
            let body = if i % 2 == 0 {
                Body::State {
                    q: m.vec(),
                    qd: m.vec(),
                    w: m.vec(),
                    b: m.vec(),
                    f: m.vec(),
                    e: m.next() as f64 * 1e-12,
                    line: m.vec(),
                }
            } else {
                Body::Wave {
                    w: m.vec(),
                    b: m.vec(),
                    q_hat: m.vec(),
                    e: -(m.next() as f64) * 1e-12,
                }
            };
            let name =
                ["plant", "", "vehicle17", &"x".repeat(300)][m.below(4) as usize].to_string();
            let mut env = Envelope::new(m.int(), &name, m.next() as f64 * 1e-9, body);
            env.run = m.int() as u32;
            env.due = env.stamp + m.below(1000) as f64 * 1e-3;
            env.hops = m.below(256) as u8;
            // keep under the size limit
            if env.encode().len() <= MAX_MESSAGE_BYTES {
                out.push(env);
            }
        }
        assert!(out.len() > 200, "{} cases", out.len());
        out
    }

    fn same(
        a: &Result<Envelope, crate::msg::DecodeError>,
        b: &Result<Envelope, crate::msg::DecodeError>,
    ) -> bool {
        match (a, b) {
            (Ok(x), Ok(y)) => x == y,
            (Err(x), Err(y)) => x.to_string() == y.to_string(),
            _ => false,
        }
    }

    #[test]
    fn states_and_waves_are_written_as_serde_writes_them() {
        for env in envelopes() {
            let mut by_hand = Vec::new();
            assert!(encode(&env, &mut by_hand));
            let mut by_serde = Vec::new();
            env.encode_serde_into(&mut by_serde);
            assert_eq!(by_hand, by_serde, "{env:?}");
        }
        // other bodies are left to serde
        let env = Envelope::new(0, "m", 0.0, Body::Reference { q_d: vec![1.0] });
        assert!(!encode(&env, &mut Vec::new()));
    }

    #[test]
    fn every_message_decodes_as_serde_decodes_it() {
        let mut m = Mix(11);
        let all = envelopes();
        let other = Envelope::new(
            3,
            "master",
            0.5,
            Body::Reference {
                q_d: vec![1.0, 2.0],
            },
        );
        let mut last: Option<Envelope> = None;
        let mut fast_taken = 0;
        let mut refused_whole = 0;
        for (k, env) in all.iter().enumerate() {
            let bytes = env.encode();
            // as written, then damaged: a byte changed, cut short, one more
            let mut cases = vec![bytes.clone()];
            for _ in 0..6 {
                let mut b = bytes.clone();
                let i = m.below(b.len() as u64) as usize;
                b[i] = m.next() as u8;
                cases.push(b);
            }
            cases.push(bytes[..m.below(bytes.len() as u64) as usize].to_vec());
            let mut longer = bytes.clone();
            longer.push(0);
            cases.push(longer);
            // a number made NaN: serde names the field
            let mut nan = env.clone();
            if let Body::State { e, .. } | Body::Wave { e, .. } = &mut nan.body {
                *e = f64::NAN;
            }
            cases.push(nan.encode_serde_bytes());
            for b in &cases {
                let want = Envelope::decode_serde(b);
                assert!(
                    same(&Envelope::decode(b), &want),
                    "case {k}: {:?} against {:?}",
                    Envelope::decode(b).map(|e| e.seq),
                    want.as_ref().map(|e| e.seq)
                );
                // into the previous message's envelope, whatever it was
                if k % 5 == 0 {
                    last = Some(other.clone());
                }
                let got = Envelope::decode_reusing(b, &mut last).cloned();
                assert!(same(&got, &want), "case {k} reusing: {b:?}");
                assert_eq!(last.is_some(), want.is_ok());
                let mut probe = env.clone();
                fast_taken += usize::from(decode_into(b, &mut probe));
            }
            // (serde refuses a message whose numbers' size in memory
            // passes the limit, though its bytes do not: so does decode)
            match Envelope::decode_serde(&bytes) {
                Ok(back) => {
                    assert_eq!(back, *env);
                }
                Err(_) => refused_whole += 1,
            }
        }
        assert!(
            refused_whole > 0 && refused_whole < all.len() / 4,
            "{refused_whole}"
        );
        // every undamaged message serde takes took the hand path too
        assert!(
            fast_taken >= all.len() - refused_whole,
            "{fast_taken} of {}",
            all.len()
        );
    }

    #[test]
    fn a_longer_varint_than_needed_is_left_to_serde() {
        let env = Envelope::new(
            5,
            "p",
            0.0,
            Body::Wave {
                w: vec![1.0],
                b: vec![2.0],
                q_hat: vec![],
                e: 0.5,
            },
        );
        let bytes = env.encode();
        // seq 5 as the marker 251 and two bytes
        let seq_at = 4 + 1 + 1; // magic, version, run
        assert_eq!(bytes[seq_at], 5);
        let mut long = bytes[..seq_at].to_vec();
        long.extend_from_slice(&[251, 5, 0]);
        long.extend_from_slice(&bytes[seq_at + 1..]);
        let mut probe = env.clone();
        assert!(!decode_into(&long, &mut probe));
        assert!(same(
            &Envelope::decode(&long),
            &Envelope::decode_serde(&long)
        ));
    }
}
