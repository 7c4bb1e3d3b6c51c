//! The map bundle: how semantic maps, instance maps and generated images travel
//! as one artifact (kinds MAP_BUNDLE, AUGMENTED_MAP_SET, GENERATED_IMAGE_SET).
//!
//! Layout (all integers little-endian):
//!
//! ```text
//! b"PARLBNDL"                       8-byte magic
//! u32 index_len, index_len bytes    JSON BundleIndex (at most MAX_INDEX_BYTES)
//! per frame, per layer in index order:
//!   u32 png_len, png_len bytes      one PNG (at most MAX_MEMBER_BYTES)
//! ```
//!
//! Nothing follows the last member. Every member is bounded and self-delimited,
//! so a receiver validates a bundle one PNG at a time as bytes arrive and never
//! holds the whole bundle ([`BundleSplitter`]).

use std::io::Write;

use serde::{Deserialize, Serialize};

/// First bytes of every bundle.
pub const MAGIC: &[u8; 8] = b"PARLBNDL";
/// Format version written in the index.
pub const VERSION: u32 = 1;
/// Largest index JSON.
pub const MAX_INDEX_BYTES: usize = 1 << 20;
/// Largest single PNG member: bounds the receiver's buffer.
pub const MAX_MEMBER_BYTES: usize = 16 << 20;

/// What one PNG member of a frame holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layer {
    /// 8-bit grey PNG of class ids (Cityscapes train ids plus the world's ids;
    /// 255 = ignore).
    Semantic,
    /// 16-bit grey PNG in Cityscapes instance encoding: `class_id * 1000 + k`
    /// for pixels of a thing instance, a value below 1000 (the class id)
    /// elsewhere.
    Instance,
    /// 8-bit RGB PNG: a generated frame.
    Image,
}

/// The bundle's table of contents.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BundleIndex {
    /// Format version, [`VERSION`].
    pub version: u32,
    /// Layers of every frame, in the order their PNGs follow.
    pub layers: Vec<Layer>,
    /// Height of every PNG, pixels.
    pub height: u32,
    /// Width of every PNG, pixels.
    pub width: u32,
    /// Frame names (e.g. the source frame's id), one per frame, in order.
    pub frames: Vec<String>,
    /// Where each frame came from, one entry per frame when present (the
    /// cloud's AUGMENTED_MAP_SET names the source robot and map of every
    /// augmented map); empty, and left out of the JSON, otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub source: Vec<FrameSource>,
    /// The task type of each frame (design, "Data": `turn`, `obstacle`,
    /// `straight`), one per frame when the robot's frames are tagged; empty,
    /// and left out of the JSON, otherwise. The cloud weighs a robot's label
    /// votes by how many frames of a map's task type its bundle holds
    /// (docs/round.md, "POLICY_TRAINING").
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tasks: Vec<String>,
}

/// Longest task tag a bundle may carry, bytes.
pub const MAX_TASK_TAG_BYTES: usize = 32;

/// The origin of one frame of a bundle made from other bundles.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameSource {
    /// Client id of the robot whose MAP_BUNDLE held the map.
    pub robot: u64,
    /// The map's frame index in that bundle.
    pub map: u32,
    /// The map's frame name in that bundle.
    pub frame: String,
    /// Instances the cloud inserted into it, in insertion order.
    #[serde(default)]
    pub inserted: Vec<InsertedInstance>,
    /// The source map's task tag in that bundle, when it had one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
}

/// One instance the cloud's Where/What module inserted into a map.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InsertedInstance {
    /// Its id in the instance map (`class_id * 1000 + k`).
    pub id: u32,
    /// Its semantic class id.
    pub class: u8,
    /// Pixels it covers.
    pub pixels: u32,
}

/// Why bytes are not a bundle.
#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
pub enum BundleError {
    /// The first 8 bytes are not [`MAGIC`].
    #[error("not a PARL bundle: bad magic")]
    BadMagic,
    /// The index is too large, not JSON or inconsistent.
    #[error("bad bundle index: {0}")]
    BadIndex(String),
    /// A member is larger than [`MAX_MEMBER_BYTES`] or empty.
    #[error(
        "frame {frame} layer {layer:?}: member of {len} bytes (must be 1..={MAX_MEMBER_BYTES})"
    )]
    BadMemberLength {
        /// Frame index.
        frame: usize,
        /// Layer.
        layer: Layer,
        /// Declared length.
        len: usize,
    },
    /// Bytes follow the last member.
    #[error("trailing bytes after the last frame")]
    TrailingBytes,
    /// The bundle ends before its last member.
    #[error("bundle ends early: {0}")]
    Truncated(String),
    /// The writer was given the wrong number of members.
    #[error("frame needs {expected} layers, got {got}")]
    WrongLayerCount {
        /// Layers in the index.
        expected: usize,
        /// Members given.
        got: usize,
    },
    /// Writing failed.
    #[error("writing bundle: {0}")]
    Io(String),
}

impl BundleIndex {
    fn check(&self) -> Result<(), BundleError> {
        if self.version != VERSION {
            return Err(BundleError::BadIndex(format!(
                "unsupported version {}",
                self.version
            )));
        }
        if self.layers.is_empty() {
            return Err(BundleError::BadIndex("no layers".into()));
        }
        if self.height == 0 || self.width == 0 {
            return Err(BundleError::BadIndex("zero height or width".into()));
        }
        if !self.source.is_empty() && self.source.len() != self.frames.len() {
            return Err(BundleError::BadIndex(format!(
                "{} source entries for {} frames",
                self.source.len(),
                self.frames.len()
            )));
        }
        if !self.tasks.is_empty() && self.tasks.len() != self.frames.len() {
            return Err(BundleError::BadIndex(format!(
                "{} task tags for {} frames",
                self.tasks.len(),
                self.frames.len()
            )));
        }
        let tags = self
            .tasks
            .iter()
            .chain(self.source.iter().filter_map(|s| s.task.as_ref()));
        if let Some(bad) = tags.into_iter().find(|t| !valid_task_tag(t)) {
            return Err(BundleError::BadIndex(format!(
                "task tag {bad:?} is not 1..={MAX_TASK_TAG_BYTES} bytes of [a-z0-9_-]"
            )));
        }
        Ok(())
    }
}

/// A task tag is a short lowercase word: it names a situation, nothing more.
fn valid_task_tag(tag: &str) -> bool {
    (1..=MAX_TASK_TAG_BYTES).contains(&tag.len())
        && tag
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

/// Writes a bundle frame by frame.
#[derive(Debug)]
pub struct BundleWriter<W: Write> {
    out: W,
    index: BundleIndex,
    written_frames: usize,
}

impl<W: Write> BundleWriter<W> {
    /// Writes the magic and the index.
    pub fn new(mut out: W, index: BundleIndex) -> Result<Self, BundleError> {
        index.check()?;
        let json = serde_json::to_vec(&index).map_err(|e| BundleError::BadIndex(e.to_string()))?;
        if json.len() > MAX_INDEX_BYTES {
            return Err(BundleError::BadIndex(format!(
                "index of {} bytes",
                json.len()
            )));
        }
        let io = |e: std::io::Error| BundleError::Io(e.to_string());
        out.write_all(MAGIC).map_err(io)?;
        out.write_all(&(json.len() as u32).to_le_bytes())
            .map_err(io)?;
        out.write_all(&json).map_err(io)?;
        Ok(Self {
            out,
            index,
            written_frames: 0,
        })
    }

    /// Appends the next frame: one encoded PNG per layer, in index order.
    pub fn push_frame(&mut self, pngs: &[&[u8]]) -> Result<(), BundleError> {
        if pngs.len() != self.index.layers.len() {
            return Err(BundleError::WrongLayerCount {
                expected: self.index.layers.len(),
                got: pngs.len(),
            });
        }
        if self.written_frames >= self.index.frames.len() {
            return Err(BundleError::BadIndex(
                "more frames than the index names".into(),
            ));
        }
        for (png, layer) in pngs.iter().zip(&self.index.layers) {
            if png.is_empty() || png.len() > MAX_MEMBER_BYTES {
                return Err(BundleError::BadMemberLength {
                    frame: self.written_frames,
                    layer: *layer,
                    len: png.len(),
                });
            }
            let io = |e: std::io::Error| BundleError::Io(e.to_string());
            self.out
                .write_all(&(png.len() as u32).to_le_bytes())
                .map_err(io)?;
            self.out.write_all(png).map_err(io)?;
        }
        self.written_frames += 1;
        Ok(())
    }

    /// Checks every frame was written and returns the sink.
    pub fn finish(mut self) -> Result<W, BundleError> {
        if self.written_frames != self.index.frames.len() {
            return Err(BundleError::Truncated(format!(
                "{} of {} frames written",
                self.written_frames,
                self.index.frames.len()
            )));
        }
        self.out
            .flush()
            .map_err(|e| BundleError::Io(e.to_string()))?;
        Ok(self.out)
    }
}

/// One complete PNG member cut out of a bundle stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Member {
    /// Frame index, 0-based.
    pub frame: usize,
    /// Which layer of the frame.
    pub layer: Layer,
    /// The encoded PNG.
    pub png: Vec<u8>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Magic,
    IndexLen,
    Index,
    MemberLen,
    Member,
    Done,
}

/// Push parser: feed bundle bytes in any pieces, get whole members back.
///
/// Memory is bounded by the largest member plus the piece fed.
#[derive(Debug)]
pub struct BundleSplitter {
    phase: Phase,
    buf: Vec<u8>,
    need: usize,
    index: Option<BundleIndex>,
    frame: usize,
    layer: usize,
}

impl Default for BundleSplitter {
    fn default() -> Self {
        Self::new()
    }
}

impl BundleSplitter {
    /// A parser at the start of a bundle.
    pub fn new() -> Self {
        Self {
            phase: Phase::Magic,
            buf: Vec::new(),
            need: MAGIC.len(),
            index: None,
            frame: 0,
            layer: 0,
        }
    }

    /// The index, once it has been read.
    pub fn index(&self) -> Option<&BundleIndex> {
        self.index.as_ref()
    }

    /// Consumes `bytes`, returning the members they complete.
    pub fn feed(&mut self, mut bytes: &[u8]) -> Result<Vec<Member>, BundleError> {
        let mut members = Vec::new();
        while !bytes.is_empty() {
            if self.phase == Phase::Done {
                return Err(BundleError::TrailingBytes);
            }
            let take = (self.need - self.buf.len()).min(bytes.len());
            self.buf.extend_from_slice(&bytes[..take]);
            bytes = &bytes[take..];
            if self.buf.len() == self.need {
                let piece = std::mem::take(&mut self.buf);
                if let Some(member) = self.advance(piece)? {
                    members.push(member);
                }
            }
        }
        Ok(members)
    }

    /// Checks the bundle ended exactly after its last member.
    pub fn finish(self) -> Result<BundleIndex, BundleError> {
        match (self.phase, self.index) {
            (Phase::Done, Some(index)) => Ok(index),
            (phase, _) => Err(BundleError::Truncated(format!(
                "stopped in {phase:?} at frame {}",
                self.frame
            ))),
        }
    }

    fn advance(&mut self, piece: Vec<u8>) -> Result<Option<Member>, BundleError> {
        match self.phase {
            Phase::Magic => {
                if piece.as_slice() != MAGIC {
                    return Err(BundleError::BadMagic);
                }
                self.expect(Phase::IndexLen, 4);
            }
            Phase::IndexLen => {
                let len = read_u32(&piece);
                if len == 0 || len > MAX_INDEX_BYTES {
                    return Err(BundleError::BadIndex(format!("index of {len} bytes")));
                }
                self.expect(Phase::Index, len);
            }
            Phase::Index => {
                let index: BundleIndex = serde_json::from_slice(&piece)
                    .map_err(|e| BundleError::BadIndex(e.to_string()))?;
                index.check()?;
                let done = index.frames.is_empty();
                self.index = Some(index);
                if done {
                    self.phase = Phase::Done;
                } else {
                    self.expect(Phase::MemberLen, 4);
                }
            }
            Phase::MemberLen => {
                let len = read_u32(&piece);
                let layer = self.current_layer();
                if len == 0 || len > MAX_MEMBER_BYTES {
                    return Err(BundleError::BadMemberLength {
                        frame: self.frame,
                        layer,
                        len,
                    });
                }
                self.expect(Phase::Member, len);
            }
            Phase::Member => {
                let member = Member {
                    frame: self.frame,
                    layer: self.current_layer(),
                    png: piece,
                };
                self.next_member();
                return Ok(Some(member));
            }
            Phase::Done => return Err(BundleError::TrailingBytes),
        }
        Ok(None)
    }

    fn expect(&mut self, phase: Phase, need: usize) {
        self.phase = phase;
        self.need = need;
        self.buf = Vec::with_capacity(need.min(MAX_CHUNK_HINT));
    }

    fn current_layer(&self) -> Layer {
        self.index
            .as_ref()
            .map_or(Layer::Semantic, |index| index.layers[self.layer])
    }

    fn next_member(&mut self) {
        let (layers, frames) = self
            .index
            .as_ref()
            .map_or((1, 0), |index| (index.layers.len(), index.frames.len()));
        self.layer += 1;
        if self.layer == layers {
            self.layer = 0;
            self.frame += 1;
        }
        if self.frame == frames {
            self.phase = Phase::Done;
            self.buf = Vec::new();
        } else {
            self.expect(Phase::MemberLen, 4);
        }
    }
}

/// Initial capacity cap of the member buffer, so a lying length prefix cannot
/// make us allocate before bytes arrive.
const MAX_CHUNK_HINT: usize = 1 << 20;

fn read_u32(piece: &[u8]) -> usize {
    let mut le = [0u8; 4];
    le.copy_from_slice(&piece[..4]);
    u32::from_le_bytes(le) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index(frames: usize) -> BundleIndex {
        BundleIndex {
            version: VERSION,
            layers: vec![Layer::Semantic, Layer::Instance],
            height: 2,
            width: 3,
            frames: (0..frames).map(|i| format!("f{i}")).collect(),
            source: Vec::new(),
            tasks: Vec::new(),
        }
    }

    fn bundle(frames: usize) -> Vec<u8> {
        let mut writer = BundleWriter::new(Vec::new(), index(frames)).expect("writer");
        for i in 0..frames {
            writer
                .push_frame(&[&[i as u8, 1, 2], &[9, 9]])
                .expect("frame");
        }
        writer.finish().expect("finish")
    }

    #[test]
    fn splits_members_fed_byte_by_byte() {
        let bytes = bundle(3);
        let mut splitter = BundleSplitter::new();
        let mut members = Vec::new();
        for b in &bytes {
            members.extend(splitter.feed(std::slice::from_ref(b)).expect("feed"));
        }
        assert_eq!(splitter.finish().expect("finish"), index(3));
        assert_eq!(members.len(), 6);
        assert_eq!(
            members[4],
            Member {
                frame: 2,
                layer: Layer::Semantic,
                png: vec![2, 1, 2]
            }
        );
        assert_eq!(members[5].layer, Layer::Instance);
    }

    #[test]
    fn task_tags_are_one_short_word_per_frame() {
        let mut tagged = index(2);
        tagged.tasks = vec!["obstacle".into(), "straight".into()];
        assert_eq!(tagged.check(), Ok(()));
        let mut short = index(2);
        short.tasks = vec!["turn".into()];
        assert!(
            matches!(short.check(), Err(BundleError::BadIndex(m)) if m.contains("1 task tags for 2 frames"))
        );
        for bad in ["", "Obstacle", "a b", &"x".repeat(MAX_TASK_TAG_BYTES + 1)] {
            let mut odd = index(1);
            odd.tasks = vec![bad.to_owned()];
            assert!(
                matches!(odd.check(), Err(BundleError::BadIndex(_))),
                "{bad:?}"
            );
        }
        let mut sourced = index(1);
        sourced.source = vec![FrameSource {
            robot: 1,
            map: 0,
            frame: "f".into(),
            inserted: Vec::new(),
            task: Some("TURN".into()),
        }];
        assert!(matches!(sourced.check(), Err(BundleError::BadIndex(_))));
    }

    #[test]
    fn rejects_truncation_trailing_bytes_and_bad_magic() {
        let bytes = bundle(2);
        let mut splitter = BundleSplitter::new();
        splitter.feed(&bytes[..bytes.len() - 1]).expect("feed");
        assert!(matches!(splitter.finish(), Err(BundleError::Truncated(_))));

        let mut splitter = BundleSplitter::new();
        let mut extra = bytes.clone();
        extra.push(0);
        assert_eq!(splitter.feed(&extra), Err(BundleError::TrailingBytes));

        let mut splitter = BundleSplitter::new();
        assert_eq!(splitter.feed(b"NOTABNDL"), Err(BundleError::BadMagic));
    }

    #[test]
    fn rejects_oversized_member_length_before_reading_it() {
        let mut bytes = bundle(1);
        let header_len = 8 + 4 + read_u32(&bytes[8..12]);
        bytes[header_len..header_len + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let mut splitter = BundleSplitter::new();
        assert!(matches!(
            splitter.feed(&bytes),
            Err(BundleError::BadMemberLength { frame: 0, .. })
        ));
    }
}
