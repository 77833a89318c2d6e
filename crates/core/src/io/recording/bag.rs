//! ROS 1 bags (format 2.0) through the `rosbag` crate: connections and chunk positions from
//! the index section, messages from the chunks (none, bz2 or lz4 compressed).

use std::io::Read;
use std::path::Path;

use rosbag::{ChunkRecord, IndexRecord, MessageRecord, RosBag};

use super::messages::{seconds, Encoding};
use super::{bad, Location, Topic, Visit};
use crate::error::{Error, Result};

/// The bag header record is padded to this many bytes after the version line.
const HEADER_BYTES: usize = 4096;
const VERSION_LINE: &[u8] = b"#ROSBAG V2.0\n";

/// An opened bag: the file and where each chunk starts.
pub(super) struct Bag {
    bag: RosBag,
    /// File offsets of the chunks, in file order.
    chunk_positions: Vec<u64>,
    /// Bag connection id → index into the topics.
    connection_topics: Vec<(u32, usize)>,
}

/// The header's `index_pos`: where the index section starts (0 while a recorder has not
/// closed the bag). The `rosbag` crate slices the file there without a check, so a bag cut
/// short is caught here first.
fn index_position(start: &[u8]) -> Option<u64> {
    let rest = start.strip_prefix(VERSION_LINE)?;
    let length = u32::from_le_bytes(rest.get(..4)?.try_into().ok()?) as usize;
    let mut fields = rest.get(4..4usize.checked_add(length)?)?;
    while fields.len() >= 4 {
        let n = u32::from_le_bytes(fields.get(..4)?.try_into().ok()?) as usize;
        let field = fields.get(4..4usize.checked_add(n)?)?;
        if let Some(value) = field.strip_prefix(b"index_pos=") {
            return Some(u64::from_le_bytes(value.try_into().ok()?));
        }
        fields = &fields[4 + n..];
    }
    None
}

impl Bag {
    /// Opens the bag at `path` and reads its index section: the topics and the chunks.
    pub(super) fn open(path: &Path, topics: &mut Vec<Topic>) -> Result<Self> {
        let mut start = Vec::with_capacity(HEADER_BYTES + VERSION_LINE.len());
        std::fs::File::open(path)
            .map_err(|e| Error::io(path, e))?
            .take((HEADER_BYTES + VERSION_LINE.len()) as u64)
            .read_to_end(&mut start)
            .map_err(|e| Error::io(path, e))?;
        let length = std::fs::metadata(path)
            .map_err(|e| Error::io(path, e))?
            .len();
        let Some(index_pos) = index_position(&start) else {
            return Err(bad(
                path,
                "not a ROS 1 bag of format 2.0 (no `#ROSBAG V2.0` header with an index position)",
            ));
        };
        if index_pos == 0 {
            return Err(bad(
                path,
                "the bag has no index: its recorder did not close it (`rosbag reindex` rebuilds \
                 the index)",
            ));
        }
        if index_pos > length {
            return Err(bad(
                path,
                format!(
                    "the bag is cut short: its index starts at byte {index_pos} but the file has \
                     {length} bytes (`rosbag reindex` recovers what was recorded)"
                ),
            ));
        }
        let bag = RosBag::new(path).map_err(|e| bad(path, format!("cannot open the bag: {e}")))?;
        let mut chunk_positions = Vec::new();
        let mut connection_topics = Vec::new();
        for record in bag.index_records() {
            match record.map_err(|e| bad(path, format!("the index section is damaged: {e}")))? {
                IndexRecord::Connection(c) => {
                    if connection_topics.iter().any(|&(id, _)| id == c.id) {
                        continue;
                    }
                    let index = Topic::register(topics, c.topic, c.tp, Some(Encoding::Ros1));
                    connection_topics.push((c.id, index));
                }
                IndexRecord::ChunkInfo(info) => chunk_positions.push(info.chunk_pos),
                IndexRecord::IndexData(_) => {}
            }
        }
        chunk_positions.sort_unstable();
        Ok(Self {
            bag,
            chunk_positions,
            connection_topics,
        })
    }

    fn topic_of(&self, connection: u32) -> Option<usize> {
        Topic::of(&self.connection_topics, connection)
    }

    /// Calls `f(topic, location, record time in s, bytes)` for every message, in file order.
    pub(super) fn for_each(&self, path: &Path, f: &mut Visit<'_>) -> Result<()> {
        let mut chunk = 0u32;
        for record in self.bag.chunk_records() {
            let record = record.map_err(|e| {
                bad(
                    path,
                    format!("chunk {chunk} cannot be read: {e} (the bag is damaged)"),
                )
            })?;
            let ChunkRecord::Chunk(c) = record else {
                continue;
            };
            let mut ordinal = 0u32;
            for message in c.messages() {
                let message = message.map_err(|e| {
                    bad(
                        path,
                        format!("a message in chunk {chunk} cannot be read: {e}"),
                    )
                })?;
                if let MessageRecord::MessageData(m) = message {
                    if let Some(topic) = self.topic_of(m.conn_id) {
                        let time_s = seconds((m.time >> 32) as i64, (m.time & 0xffff_ffff) as u32);
                        f(topic, Location { chunk, ordinal }, time_s, m.data)?;
                    }
                    ordinal += 1;
                }
            }
            chunk += 1;
        }
        if chunk as usize != self.chunk_positions.len() {
            return Err(bad(
                path,
                format!(
                    "the index lists {} chunks but the file holds {chunk} (`rosbag reindex` \
                     rebuilds the index)",
                    self.chunk_positions.len()
                ),
            ));
        }
        Ok(())
    }

    /// The bytes of the message at `location`.
    pub(super) fn read(&self, path: &Path, location: Location) -> Result<Vec<u8>> {
        let position = *self
            .chunk_positions
            .get(location.chunk as usize)
            .ok_or_else(|| bad(path, format!("there is no chunk {}", location.chunk)))?;
        let mut records = self.bag.chunk_records();
        records.seek(position).map_err(|e| {
            bad(
                path,
                format!("cannot seek to chunk {}: {e}", location.chunk),
            )
        })?;
        let chunk = match records.next() {
            Some(Ok(ChunkRecord::Chunk(c))) => c,
            Some(Err(e)) => {
                return Err(bad(
                    path,
                    format!("chunk {} cannot be read: {e}", location.chunk),
                ))
            }
            _ => return Err(bad(path, format!("no chunk at byte {position}"))),
        };
        let mut ordinal = 0u32;
        for message in chunk.messages() {
            let message = message.map_err(|e| {
                bad(
                    path,
                    format!("a message in chunk {} cannot be read: {e}", location.chunk),
                )
            })?;
            if let MessageRecord::MessageData(m) = message {
                if ordinal == location.ordinal {
                    return Ok(m.data.to_vec());
                }
                ordinal += 1;
            }
        }
        Err(bad(
            path,
            format!(
                "chunk {} has no message {}",
                location.chunk, location.ordinal
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(fields: &[(&str, &[u8])]) -> Vec<u8> {
        let mut body = Vec::new();
        for (name, value) in fields {
            let field = [name.as_bytes(), b"=", value].concat();
            body.extend((field.len() as u32).to_le_bytes());
            body.extend(field);
        }
        [VERSION_LINE, &(body.len() as u32).to_le_bytes(), &body].concat()
    }

    /// The index position is found among the header's fields, in any order; anything that is
    /// not a bag header gives none.
    #[test]
    fn index_position_is_read_from_the_header() {
        let bytes = header(&[
            ("chunk_count", &3u32.to_le_bytes()),
            ("index_pos", &4242u64.to_le_bytes()),
            ("op", &[3]),
        ]);
        assert_eq!(index_position(&bytes), Some(4242));
        assert_eq!(index_position(&bytes[..bytes.len() - 3]), None);
        assert_eq!(index_position(b"#ROSBAG V1.2\n"), None);
        assert_eq!(index_position(&header(&[("op", &[3])])), None);
    }
}
