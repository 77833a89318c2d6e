//! MCAP files through the `mcap` crate: channels and chunks from the summary section,
//! messages streamed out of one chunk at a time (none, zstd or lz4 compressed).

use std::fs::File;
use std::path::Path;

use memmap2::Mmap;

use super::messages::{seconds, Encoding, MessageKind};
use super::{Location, Topic};
use crate::error::{Error, Result};

/// MCAP's magic, at both ends of a complete file.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// An opened MCAP file: the mapped bytes and its summary.
pub(super) struct McapFile {
    map: Mmap,
    summary: mcap::Summary,
    /// Channel id → index into the topics.
    channel_topics: Vec<(u16, usize)>,
}

fn bad(path: &Path, message: impl Into<String>) -> Error {
    Error::Recording {
        path: path.to_path_buf(),
        topic: None,
        index: None,
        message: message.into(),
    }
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
            let index = match topics.iter().position(|t| t.name == channel.topic) {
                Some(i) => i,
                None => {
                    topics.push(Topic {
                        name: channel.topic.clone(),
                        kind: MessageKind::from_type_name(&type_name),
                        type_name,
                        encoding,
                    });
                    topics.len() - 1
                }
            };
            channel_topics.push((channel.id, index));
        }
        Ok(Self {
            map,
            summary,
            channel_topics,
        })
    }

    fn topic_of(&self, channel: u16) -> Option<usize> {
        self.channel_topics
            .iter()
            .find(|&&(id, _)| id == channel)
            .map(|&(_, t)| t)
    }

    /// Calls `f(topic, location, log time in s, bytes)` for every message, chunk by chunk.
    pub(super) fn for_each(
        &self,
        path: &Path,
        f: &mut dyn FnMut(usize, Location, f64, &[u8]) -> Result<()>,
    ) -> Result<()> {
        for (chunk, index) in self.summary.chunk_indexes.iter().enumerate() {
            let chunk = chunk as u32;
            let messages = self
                .summary
                .stream_chunk(&self.map, index)
                .map_err(|e| bad(path, format!("chunk {chunk} cannot be read: {e}")))?;
            for (ordinal, message) in messages.enumerate() {
                let message = message.map_err(|e| {
                    bad(
                        path,
                        format!("a message in chunk {chunk} cannot be read: {e}"),
                    )
                })?;
                if let Some(topic) = self.topic_of(message.channel.id) {
                    let location = Location {
                        chunk,
                        ordinal: ordinal as u32,
                    };
                    f(
                        topic,
                        location,
                        seconds(
                            (message.log_time / 1_000_000_000) as i64,
                            (message.log_time % 1_000_000_000) as u32,
                        ),
                        &message.data,
                    )?;
                }
            }
        }
        Ok(())
    }

    /// The bytes of the message at `location`.
    pub(super) fn read(&self, path: &Path, location: Location) -> Result<Vec<u8>> {
        let index = self
            .summary
            .chunk_indexes
            .get(location.chunk as usize)
            .ok_or_else(|| bad(path, format!("there is no chunk {}", location.chunk)))?;
        let mut messages = self.summary.stream_chunk(&self.map, index).map_err(|e| {
            bad(
                path,
                format!("chunk {} cannot be read: {e}", location.chunk),
            )
        })?;
        match messages.nth(location.ordinal as usize) {
            Some(Ok(message)) => Ok(message.data.into_owned()),
            Some(Err(e)) => Err(bad(
                path,
                format!("a message in chunk {} cannot be read: {e}", location.chunk),
            )),
            None => Err(bad(
                path,
                format!(
                    "chunk {} has no message {}",
                    location.chunk, location.ordinal
                ),
            )),
        }
    }
}
