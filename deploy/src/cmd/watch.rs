//! Watching a policy act: text frames animated in the terminal (`comix eval --render`,
//! `comix env render`) and an animated GIF (`comix eval --gif`), both fed by
//! [`comix::play::play`]'s frames. The pictures are drawn by [`comix::play::picture`].

use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use comix::play::picture::{PALETTE, cell_size, draw};
use comix::play::{Frame, FrameSink};

/// What the symbols of an env's text frames mean.
pub(crate) fn legend(env_name: &str) -> &'static str {
    if env_name.starts_with("switch") {
        "0-9 agents, a-z their goals (agent 0's is a), # wall, . free"
    } else {
        "0-9a-z agents, @ several agents on one cell, * prey, ## wall or outside, . free"
    }
}

/// Who listened to whom, as `1<-0,2  3<-0` (receiver <- senders); `-` for nobody.
pub(crate) fn listening_line(listen: &[bool], n: usize) -> String {
    let pairs: Vec<String> = (0..n)
        .filter_map(|i| {
            let from: Vec<String> = (0..n)
                .filter(|&k| k != i && listen.get(i * n + k) == Some(&true))
                .map(|k| k.to_string())
                .collect();
            (!from.is_empty()).then(|| format!("{i}<-{}", from.join(",")))
        })
        .collect();
    if pairs.is_empty() {
        "-".into()
    } else {
        pairs.join("  ")
    }
}

/// Text frames on stdout: on a terminal each frame replaces the last (clear screen, then a
/// pause of `delay`); elsewhere the frames follow each other.
pub(crate) struct TerminalAnimation {
    out: std::io::Stdout,
    tty: bool,
    delay: Duration,
    legend: &'static str,
}

impl TerminalAnimation {
    pub(crate) fn new(env_name: &str, fps: f64) -> Self {
        let out = std::io::stdout();
        Self {
            tty: out.is_terminal(),
            out,
            delay: Duration::from_secs_f64(1.0 / fps.max(0.1)),
            legend: legend(env_name),
        }
    }
}

impl FrameSink for TerminalAnimation {
    fn frame(&mut self, f: &Frame<'_>) -> std::io::Result<()> {
        let mut out = self.out.lock();
        if self.tty {
            write!(out, "\x1b[H\x1b[2J")?;
        }
        match f.step {
            Some((actions, rewards)) => writeln!(
                out,
                "episode {} t={} actions={actions:?} rewards={rewards:?}",
                f.episode, f.t
            )?,
            None => writeln!(out, "episode {} t=0 reset", f.episode)?,
        }
        out.write_all(f.text.as_bytes())?;
        if let Some(listen) = f.listen {
            writeln!(
                out,
                "listening: {}",
                listening_line(listen, f.scene.agents.len())
            )?;
        }
        writeln!(out, "legend: {}", self.legend)?;
        out.flush()?;
        drop(out);
        if self.tty {
            std::thread::sleep(self.delay);
        }
        Ok(())
    }
}

/// An animated GIF of the frames, looping, one global palette ([`PALETTE`]).
pub(crate) struct GifWriter {
    encoder: Option<gif::Encoder<BufWriter<File>>>,
    path: std::path::PathBuf,
    /// Frame delay in hundredths of a second.
    delay_cs: u16,
    frames: usize,
}

impl GifWriter {
    pub(crate) fn create(path: &Path, fps: f64) -> anyhow::Result<Self> {
        // The encoder needs the picture size, known at the first frame.
        File::create(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self {
            encoder: None,
            path: path.to_path_buf(),
            delay_cs: (100.0 / fps.max(0.1)).round().clamp(2.0, 6000.0) as u16,
            frames: 0,
        })
    }

    /// Frames written so far.
    pub(crate) fn frames(&self) -> usize {
        self.frames
    }

    /// Write the trailer and close the file.
    pub(crate) fn finish(self) -> anyhow::Result<()> {
        if let Some(enc) = self.encoder {
            let mut w = enc
                .into_inner()
                .with_context(|| format!("writing {}", self.path.display()))?;
            w.flush()
                .with_context(|| format!("writing {}", self.path.display()))?;
        }
        Ok(())
    }

    fn encoder(
        &mut self,
        width: u16,
        height: u16,
    ) -> std::io::Result<&mut gif::Encoder<BufWriter<File>>> {
        if self.encoder.is_none() {
            let palette: Vec<u8> = PALETTE.iter().flatten().copied().collect();
            let file = BufWriter::new(File::create(&self.path)?);
            let mut enc =
                gif::Encoder::new(file, width, height, &palette).map_err(std::io::Error::other)?;
            enc.set_repeat(gif::Repeat::Infinite)
                .map_err(std::io::Error::other)?;
            self.encoder = Some(enc);
        }
        Ok(self.encoder.as_mut().expect("set above"))
    }
}

impl FrameSink for GifWriter {
    fn frame(&mut self, f: &Frame<'_>) -> std::io::Result<()> {
        let pic = draw(f, cell_size(&f.scene, 320));
        let (w, h) = (
            u16::try_from(pic.width).map_err(std::io::Error::other)?,
            u16::try_from(pic.height).map_err(std::io::Error::other)?,
        );
        let delay = self.delay_cs;
        let enc = self.encoder(w, h)?;
        let mut frame = gif::Frame::from_indexed_pixels(w, h, pic.pixels, None);
        frame.delay = delay;
        enc.write_frame(&frame).map_err(std::io::Error::other)?;
        self.frames += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_listening_line_names_receivers_and_senders() {
        let n = 3;
        let mut l = vec![false; n * n];
        assert_eq!(listening_line(&l, n), "-");
        l[n] = true; // 1 <- 0
        l[n + 2] = true; // 1 <- 2
        l[2 * n] = true; // 2 <- 0
        l[0] = true; // a self pair is not listening
        assert_eq!(listening_line(&l, n), "1<-0,2  2<-0");
    }
}
