//! The stored form of a run's training records: packed columns, about a
//! seventh of their JSON.
//!
//! Why it matters: a finished 1.5M-step run has some 10,000–15,000
//! records, 0.9 MB as JSON, so each is a sled blob; and sled's recovery,
//! which every open runs (the read-only queries on a scratch copy too),
//! reads and checksums every blob written since the store was last
//! opened. With 100 runs that was most of `status --data`'s 300 ms.
//!
//! Layout (little-endian): the tag [`PACKED`]; the count `n` as a u32;
//! `n` returns as f64 bits; `n` outcome bytes ([`outcome_code`]); then per
//! record two LEB128 varints, the end step's difference from the previous
//! one's (zigzag, so any order survives) and the length. Every value comes
//! back bit for bit. Stores of format 1 may hold JSON records, as releases
//! before packing wrote them; the upgrade of format 1 stores packs them.

use sim_core::Outcome;
use worker::EpisodeRecord;

/// First bytes of a packed value: a NUL, which no JSON text starts with.
const PACKED: &[u8; 4] = b"\0rc1";
/// Fixed bytes per record before the varints: a return and an outcome.
const FIXED: usize = 9;

/// The byte an outcome is stored as. Part of the store's layout: never
/// renumber.
fn outcome_code(o: Outcome) -> u8 {
    match o {
        Outcome::Success => 0,
        Outcome::Collision => 1,
        Outcome::Stop => 2,
        Outcome::Timeout => 3,
    }
}

fn outcome_of(code: u8) -> Option<Outcome> {
    Some(match code {
        0 => Outcome::Success,
        1 => Outcome::Collision,
        2 => Outcome::Stop,
        3 => Outcome::Timeout,
        _ => return None,
    })
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn take_varint(bytes: &[u8], at: &mut usize) -> Result<u64, String> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *bytes.get(*at).ok_or("a varint runs past the end")?;
        *at += 1;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err("a varint is longer than 10 bytes".into())
}

/// The packed form of `records`.
pub(super) fn pack(records: &[EpisodeRecord]) -> Vec<u8> {
    let n = records.len();
    let mut out = Vec::with_capacity(PACKED.len() + 4 + n * (FIXED + 4));
    out.extend_from_slice(PACKED);
    // A result arrives in one message of at most `proto::MAX_MESSAGE_BYTES`
    // (64 MiB) of JSON, so it holds far fewer than 2^32 records.
    out.extend_from_slice(&(n as u32).to_le_bytes());
    for r in records {
        out.extend_from_slice(&r.episode_return.to_bits().to_le_bytes());
    }
    out.extend(records.iter().map(|r| outcome_code(r.outcome)));
    let mut last = 0u64;
    for r in records {
        let delta = r.end_step.wrapping_sub(last) as i64;
        put_varint(&mut out, ((delta << 1) ^ (delta >> 63)) as u64);
        put_varint(&mut out, u64::from(r.length));
        last = r.end_step;
    }
    out
}

/// Whether a stored value is packed records (else: JSON of format 1).
pub(super) fn is_packed(bytes: &[u8]) -> bool {
    bytes.starts_with(PACKED)
}

/// Records from a stored value; the error says what is wrong with it.
pub(super) fn unpack(bytes: &[u8]) -> Result<Vec<EpisodeRecord>, String> {
    let Some(body) = bytes.strip_prefix(PACKED) else {
        return Err(format!("{} bytes that are not packed records", bytes.len()));
    };
    let (count, body) = body.split_first_chunk::<4>().ok_or("the record count is cut off")?;
    let n = u32::from_le_bytes(*count) as usize;
    // Checked before anything is allocated for `n`.
    if body.len() < n * (FIXED + 2) {
        return Err(format!("{n} records need at least {} bytes; {} are stored", n * (FIXED + 2), body.len()));
    }
    let (returns, rest) = body.split_at(n * 8);
    let (outcomes, varints) = rest.split_at(n);
    let mut at = 0;
    let mut last = 0u64;
    let mut out = Vec::with_capacity(n);
    for (i, (ret, &code)) in returns.chunks_exact(8).zip(outcomes).enumerate() {
        let bits = u64::from_le_bytes(ret.try_into().map_err(|_| "a return is cut off")?);
        let outcome = outcome_of(code).ok_or_else(|| format!("record {i} has outcome code {code}"))?;
        let zz = take_varint(varints, &mut at)?;
        let delta = ((zz >> 1) as i64) ^ -((zz & 1) as i64);
        let length =
            u32::try_from(take_varint(varints, &mut at)?).map_err(|_| format!("record {i}'s length is past u32"))?;
        last = last.wrapping_add(delta as u64);
        out.push(EpisodeRecord { end_step: last, episode_return: f64::from_bits(bits), length, outcome });
    }
    if at != varints.len() {
        return Err(format!("{} bytes follow the last record", varints.len() - at));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(end_step: u64, episode_return: f64, length: u32, outcome: Outcome) -> EpisodeRecord {
        EpisodeRecord { end_step, episode_return, length, outcome }
    }

    fn same_bits(a: &[EpisodeRecord], b: &[EpisodeRecord]) -> bool {
        a.len() == b.len()
            && a.iter().zip(b).all(|(x, y)| {
                (x.end_step, x.episode_return.to_bits(), x.length, x.outcome)
                    == (y.end_step, y.episode_return.to_bits(), y.length, y.outcome)
            })
    }

    #[test]
    fn packing_keeps_every_bit_in_a_seventh_of_the_json() {
        let mut records = vec![
            rec(87, -12.5, 87, Outcome::Success),
            rec(150, -0.0, 63, Outcome::Collision),
            rec(150, f64::NAN, 0, Outcome::Stop),
            rec(40, f64::MIN_POSITIVE, u32::MAX, Outcome::Timeout),
            rec(u64::MAX, f64::INFINITY, 1, Outcome::Success),
            rec(0, -1e300, 7, Outcome::Success),
        ];
        let packed = pack(&records);
        assert!(same_bits(&unpack(&packed).unwrap(), &records));
        assert!(unpack(&pack(&[])).unwrap().is_empty());

        // A run's worth, as the worker writes them: back to back.
        records.clear();
        let mut step = 0;
        for k in 0..10_000u32 {
            let length = 60 + (k * 37) % 240;
            step += u64::from(length);
            records.push(rec(step, -80.0 + f64::from(k) * 0.00731, length, Outcome::Success));
        }
        let packed = pack(&records);
        let json = serde_json::to_vec(&records).unwrap();
        assert!(same_bits(&unpack(&packed).unwrap(), &records));
        // At most 8 + 1 + 2 + 2 bytes a record, against about 90 as JSON.
        assert!(packed.len() <= 8 + 10_000 * 13, "{}", packed.len());
        assert!(packed.len() * 6 < json.len(), "{} against {}", packed.len(), json.len());
    }

    #[test]
    fn damaged_values_are_refused_with_what_is_wrong() {
        let packed = pack(&[rec(87, -12.5, 87, Outcome::Success), rec(150, 3.25, 63, Outcome::Collision)]);
        let cut = |n: usize| unpack(&packed[..packed.len() - n]).unwrap_err();
        assert!(cut(1).contains("past the end"), "{}", cut(1));
        assert!(cut(5).contains("at least"), "{}", cut(5));
        assert!(unpack(&packed[..6]).unwrap_err().contains("count"));
        let mut longer = packed.clone();
        longer.push(0);
        assert!(unpack(&longer).unwrap_err().contains("follow"));
        let mut bad = packed.clone();
        bad[8 + 16] = 9;
        assert!(unpack(&bad).unwrap_err().contains("outcome code 9"));
        // A huge count is refused before it is allocated for.
        let mut huge = PACKED.to_vec();
        huge.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(unpack(&huge).unwrap_err().contains("4294967295 records"));
        assert!(unpack(b"[{").unwrap_err().contains("not packed"));
        assert!(!is_packed(b"[{") && is_packed(&packed));
    }
}
