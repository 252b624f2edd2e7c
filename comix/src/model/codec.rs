//! A tiny section container for weight and learner-state bytes: magic, version, named
//! length-prefixed sections, and an XXH3-64 checksum over everything before it, so truncated or
//! corrupted input is rejected before any section reaches a decoder.
//!
//! Layout (little endian): `magic [4] | version u32 | count u32 | count × (name_len u16 | name |
//! len u64 | bytes) | xxh3_64 u64`.

/// XXH3, 64 bit (memory speed; FNV-1a byte by byte was 13 % of a training run).
pub(crate) fn checksum64(bytes: &[u8]) -> u64 {
    xxhash_rust::xxh3::xxh3_64(bytes)
}

pub(crate) fn encode(magic: &[u8; 4], version: u32, sections: &[(&str, &[u8])]) -> Vec<u8> {
    let total: usize = sections
        .iter()
        .map(|(n, b)| 2 + n.len() + 8 + b.len())
        .sum();
    let mut out = Vec::with_capacity(16 + total + 8);
    out.extend_from_slice(magic);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(sections.len() as u32).to_le_bytes());
    for (name, bytes) in sections {
        out.extend_from_slice(&(name.len() as u16).to_le_bytes());
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(bytes);
    }
    let sum = checksum64(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
}

/// Cursor over a byte slice that never reads past its end.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, len: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(len)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| {
                format!(
                    "truncated: wanted {len} bytes at offset {}, have {}",
                    self.pos,
                    self.bytes.len()
                )
            })?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
}

/// The named sections, in order, or a message saying what is wrong.
pub(crate) fn decode<'a>(
    bytes: &'a [u8],
    magic: &[u8; 4],
    version: u32,
) -> Result<Vec<(String, &'a [u8])>, String> {
    if bytes.len() < 20 {
        return Err(format!("{} bytes is too short", bytes.len()));
    }
    let (body, tail) = bytes.split_at(bytes.len() - 8);
    let mut sum = [0u8; 8];
    sum.copy_from_slice(tail);
    if &body[..4] != magic {
        return Err(format!("bad magic {:?}, expected {:?}", &body[..4], magic));
    }
    if u64::from_le_bytes(sum) != checksum64(body) {
        return Err("checksum mismatch (truncated or corrupted)".into());
    }
    let mut r = Reader {
        bytes: body,
        pos: 4,
    };
    let got_version = u32::from_le_bytes(r.array()?);
    if got_version != version {
        return Err(format!(
            "format version {got_version}, this build reads {version}"
        ));
    }
    let count = u32::from_le_bytes(r.array()?) as usize;
    let mut out = Vec::with_capacity(count.min(64));
    for _ in 0..count {
        let name_len = u16::from_le_bytes(r.array()?) as usize;
        let name = std::str::from_utf8(r.take(name_len)?)
            .map_err(|_| "section name is not UTF-8".to_string())?;
        let len = usize::try_from(u64::from_le_bytes(r.array()?))
            .map_err(|_| "section too large".to_string())?;
        out.push((name.to_string(), r.take(len)?));
    }
    if r.pos != body.len() {
        return Err(format!("{} trailing bytes", body.len() - r.pos));
    }
    Ok(out)
}

/// The section called `name`.
pub(crate) fn section<'a>(sections: &[(String, &'a [u8])], name: &str) -> Result<&'a [u8], String> {
    sections
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, b)| *b)
        .ok_or_else(|| format!("missing section {name:?}"))
}

/// `u64` words as bytes and back (size headers).
pub(crate) fn words_to_bytes(words: &[u64]) -> Vec<u8> {
    words.iter().flat_map(|w| w.to_le_bytes()).collect()
}

pub(crate) fn bytes_to_words(bytes: &[u8]) -> Result<Vec<u64>, String> {
    if !bytes.len().is_multiple_of(8) {
        return Err(format!("{} bytes is not a list of u64", bytes.len()));
    }
    Ok(bytes
        .chunks_exact(8)
        .map(|c| {
            let mut a = [0u8; 8];
            a.copy_from_slice(c);
            u64::from_le_bytes(a)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_every_corruption_is_an_error() {
        let bytes = encode(b"TEST", 3, &[("a", b"hello"), ("bb", &[1, 2, 3])]);
        let s = decode(&bytes, b"TEST", 3).unwrap();
        assert_eq!(section(&s, "a").unwrap(), b"hello");
        assert_eq!(section(&s, "bb").unwrap(), &[1, 2, 3]);
        assert!(section(&s, "c").is_err());
        assert!(decode(&bytes, b"TEST", 4).is_err());
        assert!(decode(&bytes, b"NOPE", 3).is_err());
        for cut in 0..bytes.len() {
            assert!(
                decode(&bytes[..cut], b"TEST", 3).is_err(),
                "truncated at {cut}"
            );
        }
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x40;
            assert!(decode(&b, b"TEST", 3).is_err(), "flip at {i}");
        }
        assert_eq!(
            bytes_to_words(&words_to_bytes(&[1, u64::MAX])).unwrap(),
            vec![1, u64::MAX]
        );
    }
}
