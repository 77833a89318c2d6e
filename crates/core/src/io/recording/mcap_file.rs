//! MCAP files through the `mcap` crate: channels and chunks from the summary section,
//! messages streamed out of one chunk at a time (none, zstd or lz4 compressed).

use std::fs::File;
use std::path::Path;

use std::ops::ControlFlow;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use memmap2::Mmap;

use super::messages::{seconds, Encoding};
use super::{bad, Location, Topic, Visit};
use crate::error::{Error, Result};

/// MCAP's magic, at both ends of a complete file.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The largest chunk pvmap decompresses, in bytes. Recorders write chunks of 1–8 MB; the
/// `mcap` crate allocates a chunk's stated size before decompressing it, so a damaged size
/// must be refused before it is asked for.
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// What a chunk's walk calls for each message: `(ordinal, channel, log time in ns, bytes)`.
type ChunkVisit<'a> = dyn FnMut(u32, u16, u64, &[u8]) -> Result<ControlFlow<()>> + 'a;

/// An opened MCAP file: the mapped bytes and its summary.
pub(super) struct McapFile {
    map: Mmap,
    summary: mcap::Summary,
    /// Channel id → index into the topics.
    channel_topics: Vec<(u16, usize)>,
}

impl McapFile {
    /// Maps the file at `path` and reads its summary: the topics and the chunk index.
    pub(super) fn open(path: &Path, topics: &mut Vec<Topic>) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is only read. Another process truncating or rewriting the file while
        // it is mapped could change what is read (or fault on a truncation), as with every
        // memory-mapped reader of recordings (the `mcap` and `rosbag` crates map theirs);
        // recordings are not written while pvmap reads them.
        #[allow(unsafe_code)]
        let map = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        if !map.starts_with(MAGIC) {
            return Err(bad(path, "not an MCAP file (no MCAP magic at its start)"));
        }
        if map.len() < 2 * MAGIC.len() + 8 || !map.ends_with(MAGIC) {
            return Err(bad(
                path,
                "the file is cut short (no MCAP magic at its end): its recorder did not finish \
                 it (`mcap recover` rewrites what was recorded)",
            ));
        }
        let summary = match mcap::Summary::read(&map) {
            Ok(Some(summary)) => summary,
            Ok(None) => {
                return Err(bad(
                    path,
                    "the file has no summary section, so its messages cannot be found without \
                     reading it all (`mcap recover` writes one)",
                ))
            }
            Err(e) => return Err(bad(path, format!("the summary section is damaged: {e}"))),
        };
        if summary.chunk_indexes.is_empty()
            && summary.stats.as_ref().is_some_and(|s| s.message_count > 0)
        {
            return Err(bad(
                path,
                "the file's messages are not in indexed chunks; pvmap reads chunked MCAP (what \
                 ROS 2's recorder writes; `mcap convert` rewrites others)",
            ));
        }
        for (k, chunk) in summary.chunk_indexes.iter().enumerate() {
            let end = chunk.chunk_start_offset.checked_add(chunk.chunk_length);
            let ok = end
                .is_some_and(|end| end <= map.len() as u64 && chunk.chunk_start_offset + 9 <= end);
            // The chunk record's own header: opcode, length, start and end time, then the
            // uncompressed size, which must agree with the index.
            let at = chunk.chunk_start_offset as usize + 1 + 8 + 16;
            let stated = map
                .get(at..at + 8)
                .and_then(|b| b.try_into().ok())
                .map(u64::from_le_bytes);
            if ok
                && (stated != Some(chunk.uncompressed_size)
                    || chunk.uncompressed_size > MAX_CHUNK_BYTES)
            {
                return Err(bad(
                    path,
                    format!(
                        "chunk {k} says it holds {} bytes and its index says {}: the file is \
                         damaged (or the chunk is over pvmap's {} GiB limit)",
                        stated.unwrap_or(0),
                        chunk.uncompressed_size,
                        MAX_CHUNK_BYTES >> 30
                    ),
                ));
            }
            if !ok {
                return Err(bad(
                    path,
                    format!(
                        "chunk {k} lies outside the file (bytes {} + {}; the file has {})",
                        chunk.chunk_start_offset,
                        chunk.chunk_length,
                        map.len()
                    ),
                ));
            }
        }
        let mut channels: Vec<_> = summary.channels.values().collect();
        channels.sort_by_key(|c| c.id);
        let mut channel_topics = Vec::new();
        for channel in channels {
            let type_name = channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let encoding = match channel.message_encoding.as_str() {
                "ros1" => Some(Encoding::Ros1),
                "cdr" => Some(Encoding::Cdr),
                _ => None,
            };
            let index = Topic::register(topics, &channel.topic, &type_name, encoding);
            channel_topics.push((channel.id, index));
        }
        Ok(Self {
            map,
            summary,
            channel_topics,
        })
    }

    fn topic_of(&self, channel: u16) -> Option<usize> {
        Topic::of(&self.channel_topics, channel)
    }

    /// Calls `f(ordinal, channel, log time in ns, bytes)` for the messages of chunk `k`, in
    /// order, until `f` says to stop. The chunk is decompressed through the `mcap` crate's
    /// sans-IO reader with records bounded by the chunk's (checked) uncompressed size, so a
    /// damaged record length is an error, not an allocation of what it claims.
    fn chunk_messages(&self, path: &Path, k: usize, f: &mut ChunkVisit<'_>) -> Result<()> {
        let fail = |e: mcap::McapError| bad(path, format!("chunk {k} cannot be read: {e}"));
        let index = self
            .summary
            .chunk_indexes
            .get(k)
            .ok_or_else(|| bad(path, format!("there is no chunk {k}")))?;
        // Checked against the file's length when it was opened.
        let start = index.chunk_start_offset as usize;
        let end = start + index.chunk_length as usize;
        let mut remaining = self.map.get(start..end).unwrap_or_default();
        let limit = usize::try_from(index.uncompressed_size.max(1)).unwrap_or(usize::MAX);
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_record_length_limit(limit),
        );
        let mut ordinal = 0u32;
        while let Some(event) = reader.next_event() {
            match event.map_err(fail)? {
                LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(remaining.len());
                    reader.insert(n).copy_from_slice(&remaining[..n]);
                    reader.notify_read(n);
                    remaining = &remaining[n..];
                }
                LinearReadEvent::Record { data, opcode } => {
                    if let Record::Message { header, data } =
                        mcap::read::parse_record(opcode, data).map_err(fail)?
                    {
                        let flow = f(ordinal, header.channel_id, header.log_time, &data)?;
                        if flow.is_break() {
                            return Ok(());
                        }
                        ordinal += 1;
                    }
                }
            }
        }
        Ok(())
    }

    /// Calls `f(topic, location, log time in s, bytes)` for every message, chunk by chunk.
    pub(super) fn for_each(&self, path: &Path, f: &mut Visit<'_>) -> Result<()> {
        for chunk in 0..self.summary.chunk_indexes.len() {
            self.chunk_messages(path, chunk, &mut |ordinal, channel, log_time, data| {
                if let Some(topic) = self.topic_of(channel) {
                    let location = Location {
                        chunk: chunk as u32,
                        ordinal,
                    };
                    let time_s = seconds(
                        (log_time / 1_000_000_000) as i64,
                        (log_time % 1_000_000_000) as u32,
                    );
                    f(topic, location, time_s, data)?;
                }
                Ok(ControlFlow::Continue(()))
            })?;
        }
        Ok(())
    }

    /// The bytes of the message at `location`.
    pub(super) fn read(&self, path: &Path, location: Location) -> Result<Vec<u8>> {
        let mut found = None;
        self.chunk_messages(path, location.chunk as usize, &mut |ordinal, _, _, data| {
            Ok(if ordinal == location.ordinal {
                found = Some(data.to_vec());
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            })
        })?;
        found.ok_or_else(|| {
            bad(
                path,
                format!(
                    "chunk {} has no message {}",
                    location.chunk, location.ordinal
                ),
            )
        })
    }
}
