//! The shard index: `(offset, nbytes)` little-endian `u64` pairs for every inner chunk of the shard
//! in C order of inner-chunk coordinates, followed by the CRC32C (Castagnoli) of those bytes.
//! An absent chunk is `(u64::MAX, u64::MAX)`. The index sits at the end of the shard file.

/// Marker of an absent (fill-valued) inner chunk.
pub const EMPTY: u64 = u64::MAX;

/// Bytes taken by the index of a shard with `num_chunks` inner chunks.
pub fn encoded_len(num_chunks: u64) -> u64 {
    16 * num_chunks + 4
}

/// Encodes `entries` (one `(offset, nbytes)` per inner chunk, C order).
pub fn encode(entries: &[(u64, u64)]) -> Vec<u8> {
    let mut out = Vec::with_capacity(entries.len() * 16 + 4);
    for &(off, len) in entries {
        out.extend_from_slice(&off.to_le_bytes());
        out.extend_from_slice(&len.to_le_bytes());
    }
    let crc = crc32c::crc32c(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// Decodes and verifies an index of `num_chunks` entries.
pub fn decode(bytes: &[u8], num_chunks: u64) -> Result<Vec<(u64, u64)>, String> {
    let expected = encoded_len(num_chunks);
    if bytes.len() as u64 != expected {
        return Err(format!(
            "shard index is {} bytes, expected {expected}",
            bytes.len()
        ));
    }
    let (body, crc_bytes) = bytes.split_at(bytes.len() - 4);
    let mut crc = [0u8; 4];
    crc.copy_from_slice(crc_bytes);
    let stored = u32::from_le_bytes(crc);
    let actual = crc32c::crc32c(body);
    if stored != actual {
        return Err(format!(
            "shard index checksum mismatch (crc32c stored {stored:#010x}, computed {actual:#010x})"
        ));
    }
    let mut entries = Vec::with_capacity(num_chunks as usize);
    for pair in body.chunks_exact(16) {
        let mut a = [0u8; 8];
        let mut b = [0u8; 8];
        a.copy_from_slice(&pair[..8]);
        b.copy_from_slice(&pair[8..]);
        entries.push((u64::from_le_bytes(a), u64::from_le_bytes(b)));
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_crc_check() {
        let e = vec![(0, 4096), (EMPTY, EMPTY), (4096, 4096)];
        let mut bytes = encode(&e);
        assert_eq!(bytes.len() as u64, encoded_len(3));
        assert_eq!(decode(&bytes, 3), Ok(e));
        bytes[5] ^= 1;
        assert!(decode(&bytes, 3).unwrap_err().contains("checksum"));
        assert!(decode(&bytes[1..], 3).unwrap_err().contains("expected"));
    }

    #[test]
    fn crc32c_known_vector() {
        // RFC 3720 test vector: 32 bytes of zeros.
        assert_eq!(crc32c::crc32c(&[0u8; 32]), 0x8a91_36aa);
    }
}
