//! The file under an MCAP writer: buffered, counting how far the file extends (for rotation
//! by size), and making each flush durable.
//!
//! The MCAP writer calls `flush` only when the recorder closes a chunk on its flush
//! interval, so syncing there bounds what a power loss can take to one interval, at the
//! cost of one `fdatasync` per interval.

use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// A buffered file that knows its length and syncs on flush.
pub(crate) struct FileSink {
    inner: BufWriter<File>,
    position: u64,
    /// Highest byte offset written so far: the file's length once the buffer is out.
    length: Arc<AtomicU64>,
    sync_on_flush: bool,
}

impl FileSink {
    /// Wraps `file` (empty, freshly created). `length` is shared with the recorder.
    pub(crate) fn new(file: File, length: Arc<AtomicU64>, sync_on_flush: bool) -> Self {
        length.store(0, Ordering::Relaxed);
        Self { inner: BufWriter::with_capacity(64 * 1024, file), position: 0, length, sync_on_flush }
    }

    /// Writes out the buffer and hands back the file.
    pub(crate) fn into_file(self) -> io::Result<File> {
        self.inner.into_inner().map_err(io::IntoInnerError::into_error)
    }
}

impl Write for FileSink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let written = self.inner.write(buf)?;
        self.position += written as u64;
        self.length.fetch_max(self.position, Ordering::Relaxed);
        Ok(written)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()?;
        if self.sync_on_flush {
            self.inner.get_ref().sync_data()?;
        }
        Ok(())
    }
}

impl Seek for FileSink {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        self.position = self.inner.seek(to)?;
        Ok(self.position)
    }

    fn stream_position(&mut self) -> io::Result<u64> {
        // BufWriter's own would flush on every call; the position is known here.
        Ok(self.position)
    }
}
