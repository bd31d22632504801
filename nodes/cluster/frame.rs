//! One frame across the ranks, step by step ([`ClusterRenderer::render_view`]): every rank
//! renders its partial image; sends each band's non-zero box to the band's owner; the owners
//! add their band in rank order and send it to rank 0; rank 0 runs the global filters and the
//! balancer and tells every rank how the frame went.

use drr_engine::{Backend, Frame};

use super::bands::{
    CompositeStats, Compositing, RankFrame, Rect, Status, add_rect, band, crop, nonzero_box,
};
use super::codec::{Failure, decode, encode, encode_failed, f32_bytes, f32s};
use super::error::ClusterError;
use super::fault::FaultKind;
use super::renderer::{ClusterFrame, ClusterRenderer};
use super::transport::Transport;
use crate::render::{DrrError, Image};
use crate::vocab::{Drr, ImageKind, View};

/// A frame's image and how it is composited.
struct Shape {
    /// Frame number, counting the warm-up frame as 0.
    no: u64,
    rows: usize,
    cols: usize,
    scheme: Compositing,
    /// Ranks that own a band: every rank (direct send) or rank 0 (gather).
    owners: usize,
    /// What the ranks are doing, for a timeout's message.
    what: String,
}

impl Shape {
    /// Rows [r0, r1) of band `b`.
    fn band(&self, b: usize) -> (usize, usize) {
        band(b, self.owners, self.rows)
    }
}

/// This rank's partial image, or why it has none.
struct Partial {
    image: Option<Image>,
    frame: Option<Frame<Drr>>,
    /// This rank's own error, handed back as it was when the frame fails for it.
    error: Option<DrrError>,
    /// The error as the other ranks hear of it.
    failure: Option<Failure>,
    /// What the other ranks hear of the render (its `rect` is per band).
    info: RankFrame,
}

/// What the first exchange brought.
struct Boxes {
    /// Owners: a message from every other rank, in rank order.
    received: Vec<Vec<u8>>,
    /// This rank's non-zero box in each band (empty when it has no image).
    own: Vec<Rect>,
    /// Pixel bytes this rank sent.
    sent_bytes: usize,
}

/// An owner's band, summed.
struct Band {
    rows: (usize, usize),
    sum: Vec<f32>,
    /// What each rank said about its frame (filled on owners).
    infos: Vec<RankFrame>,
    /// The failure of the lowest rank that reported one.
    failure: Option<Failure>,
}

/// Keeps the failure of the lowest rank.
fn keep_first(first: &mut Option<Failure>, f: Failure) {
    if first.as_ref().is_none_or(|g| f.rank < g.rank) {
        *first = Some(f);
    }
}

impl<B: Backend, T: Transport> ClusterRenderer<B, T> {
    /// Renders `view` on every rank (all call it); the image comes back on rank 0.
    ///
    /// A [`Fault`](super::Fault) of kind `Hang` or `Exit` for this rank and frame returns
    /// [`ClusterError::Injected`] before any message, for the caller to act out.
    pub fn render_view(&mut self, view: &View) -> Result<ClusterFrame, ClusterError> {
        let shape = self.shape(view);
        let injected = self.injected_fault(shape.no)?;
        let mut mine = self.render_partial(view, injected);

        let t1 = self.now();
        let boxes = self.send_boxes(&shape, &mine)?;
        let bytes_in: usize = boxes.received.iter().map(Vec::len).sum();
        self.span("mpi: exchange", t1, boxes.sent_bytes);

        let t2 = self.now();
        let mut band = self.add_band(&shape, &mine, &boxes)?;
        self.span("mpi: sum", t2, 0);

        let t3 = self.now();
        let (image, collected_in, band_bytes) = self.collect_bands(&shape, &mut band)?;
        self.span("mpi: collect", t3, collected_in);
        let t_sum = self.now();

        let mut out_image = None;
        let mut stats = None;
        let mut rebalance = None;
        if self.comm.rank() == 0 {
            let filter_ns;
            (out_image, filter_ns) = self.filter_sum(&shape, image, &mut band, &mut mine);
            rebalance = self.balance(&band);
            let latest = band
                .infos
                .iter()
                .enumerate()
                .map(|(q, i)| i.done_ns as i128 + self.offsets.get(q).map_or(0, |o| o.0) as i128)
                .max()
                .unwrap_or(0);
            stats = Some(CompositeStats {
                scheme: shape.scheme,
                render_ns: band.infos.iter().map(|i| i.render_ns).collect(),
                composite_ns: (t_sum as i128 - latest).max(0) as u64,
                exchange_ns: t2 - t1,
                sum_ns: t3 - t2,
                collect_ns: t_sum - t3,
                filter_ns,
                bytes_in: bytes_in + collected_in,
                bytes_moved: boxes.sent_bytes + band_bytes,
                march_ns: march_of_all(&band.infos),
            });
        }

        let status = self.share_status(&shape, &band, rebalance)?;
        self.frames += 1;
        if let Some(f) = status.failed {
            return Err(f.error(self.comm.rank(), &mut mine.error));
        }
        if let Some(w) = status.rebalance {
            self.renderer.reshare(w)?;
        }
        let local = mine
            .frame
            .ok_or_else(|| ClusterError::Protocol("a frame without a render".into()))?;
        Ok(ClusterFrame {
            image: out_image,
            local,
            stats,
        })
    }

    fn shape(&self, view: &View) -> Shape {
        let (rows, cols) = (view.projection.rows, view.projection.cols);
        let n = self.comm.size();
        let scheme = self.compositing.resolve(n, rows * cols);
        Shape {
            no: self.frames,
            rows,
            cols,
            scheme,
            owners: if scheme == Compositing::DirectSend {
                n
            } else {
                1
            },
            what: format!("compositing frame {}", self.frames),
        }
    }

    /// The test hook's fault for this rank at frame `no`: `Fail` becomes this rank's error,
    /// reported through the frame as a real one would be; `Hang` and `Exit` go back to the
    /// caller at once.
    fn injected_fault(&self, no: u64) -> Result<Option<DrrError>, ClusterError> {
        let me = self.comm.rank();
        match self.fault.filter(|f| f.rank == me && f.frame == no) {
            None => Ok(None),
            Some(f) if f.kind == FaultKind::Fail => Ok(Some(DrrError::InjectedFault { frame: no })),
            Some(f) => Err(ClusterError::Injected {
                kind: f.kind,
                frame: no,
            }),
        }
    }

    /// This rank's bricks rendered into its partial image (the tiles composited, without the
    /// global filters).
    fn render_partial(&mut self, view: &View, injected: Option<DrrError>) -> Partial {
        let t_start = self.now();
        let rendered = match injected {
            Some(e) => Err(e),
            None => self.renderer.render_view_frame(view),
        };
        let t_done = self.now();
        let (image, frame, error) = match rendered {
            Ok((i, f)) => (Some(i), Some(f), None),
            Err(e) => (None, None, Some(e)),
        };
        if let (Some(t), Some(f)) = (&mut self.trace, &frame) {
            t.push_frame(f);
        }
        let times = frame
            .as_ref()
            .map(crate::calibration::march_time_by_device)
            .unwrap_or_default();
        let march_ns = self
            .renderer
            .plan()
            .devices
            .iter()
            .map(|d| times.iter().find(|(k, _)| *k == d.id.0).map(|t| t.1))
            .collect();
        let failure = error.as_ref().map(|e| self.comm.failure(e.to_string()));
        Partial {
            image,
            frame,
            error,
            failure,
            info: RankFrame {
                render_ns: t_done - t_start,
                done_ns: t_done,
                march_ns,
                rect: Rect::default(),
            },
        }
    }

    /// Step 1: each band's non-zero box to its owner (or this rank's failure to every owner);
    /// the owners receive one message from every other rank.
    fn send_boxes(&mut self, shape: &Shape, mine: &Partial) -> Result<Boxes, ClusterError> {
        let (me, n) = (self.comm.rank(), self.comm.size());
        let tag = self.comm.next_tag();
        let mut sends = Vec::new();
        let mut sent_bytes = 0usize;
        let mut own = Vec::with_capacity(shape.owners);
        for b in 0..shape.owners {
            let msg = match (&mine.image, &mine.failure) {
                (Some(p), None) => {
                    let rect = nonzero_box(&p.data, shape.cols, shape.band(b));
                    own.push(rect);
                    if b == me {
                        continue;
                    }
                    let body = f32_bytes(&crop(&p.data, shape.cols, rect));
                    sent_bytes += body.len();
                    let header = RankFrame {
                        rect,
                        ..mine.info.clone()
                    };
                    encode(&header, &body)
                }
                (_, Some(f)) => encode_failed(f),
                (None, None) => encode_failed(&self.comm.failure("no image")),
            };
            if b != me {
                sends.push((b, msg));
            }
        }
        let from: Vec<usize> = if me < shape.owners {
            (0..n).filter(|&q| q != me).collect()
        } else {
            Vec::new()
        };
        let timeout = self.comm.timeout;
        let received = self
            .comm
            .exchange(tag, sends, &from, timeout, &shape.what)?;
        Ok(Boxes {
            received,
            own,
            sent_bytes,
        })
    }

    /// An owner adds its band in rank order: its own box and every other rank's.
    fn add_band(&self, shape: &Shape, mine: &Partial, boxes: &Boxes) -> Result<Band, ClusterError> {
        let (me, n) = (self.comm.rank(), self.comm.size());
        let mut band = Band {
            rows: (0, 0),
            sum: Vec::new(),
            infos: vec![RankFrame::default(); n],
            failure: mine.failure.clone(),
        };
        if me >= shape.owners {
            return Ok(band);
        }
        let (r0, r1) = shape.band(me);
        let cols = shape.cols;
        band.rows = (r0, r1);
        band.sum = vec![0f32; (r1 - r0) * cols];
        let mut msgs = boxes.received.iter();
        for q in 0..n {
            if q == me {
                band.infos[q] = RankFrame {
                    rect: boxes.own.get(me).copied().unwrap_or_default(),
                    ..mine.info.clone()
                };
                if let Some(p) = &mine.image {
                    let rect = boxes.own[me];
                    add_rect(&mut band.sum, cols, r0, rect, &crop(&p.data, cols, rect));
                }
                continue;
            }
            let m = msgs
                .next()
                .ok_or_else(|| ClusterError::Protocol("a message is missing".into()))?;
            match decode::<RankFrame>(m)? {
                Ok((h, body)) => {
                    let r = h.rect;
                    let inside = r.rows == 0
                        || (r.row0 >= r0 && r.row0 + r.rows <= r1 && r.col0 + r.cols <= cols);
                    if !inside || r.rows * r.cols * 4 != body.len() {
                        return Err(ClusterError::Protocol(format!(
                            "rank {q} sent a box outside band {me}"
                        )));
                    }
                    add_rect(&mut band.sum, cols, r0, r, &f32s(body));
                    band.infos[q] = h;
                }
                Err(f) => keep_first(&mut band.failure, f),
            }
        }
        Ok(band)
    }

    /// Step 2: the bands to rank 0, which pieces the image together. Returns the image (rank
    /// 0), the bytes rank 0 received and the bytes this rank sent.
    fn collect_bands(
        &mut self,
        shape: &Shape,
        band: &mut Band,
    ) -> Result<(Option<Vec<f32>>, usize, usize), ClusterError> {
        let me = self.comm.rank();
        let tag = self.comm.next_tag();
        let timeout = self.comm.timeout;
        let (r0, r1) = band.rows;
        let cols = shape.cols;
        if me == 0 {
            let from: Vec<usize> = (1..shape.owners).collect();
            let bands = self
                .comm
                .exchange(tag, Vec::new(), &from, timeout, &shape.what)?;
            let received = bands.iter().map(Vec::len).sum();
            let mut img = vec![0f32; shape.rows * cols];
            img[r0 * cols..r1 * cols].copy_from_slice(&band.sum);
            for (k, m) in bands.iter().enumerate() {
                let b = k + 1;
                let (s0, s1) = shape.band(b);
                match decode::<Rect>(m)? {
                    Ok((_, body)) if body.len() == (s1 - s0) * cols * 4 => {
                        img[s0 * cols..s1 * cols].copy_from_slice(&f32s(body));
                    }
                    Ok(_) => {
                        return Err(ClusterError::Protocol(format!(
                            "rank {b} sent a band of the wrong size"
                        )));
                    }
                    Err(f) => keep_first(&mut band.failure, f),
                }
            }
            Ok((Some(img), received, 0))
        } else if me < shape.owners {
            let msg = match &band.failure {
                Some(f) => encode_failed(f),
                None => encode(
                    &Rect {
                        row0: r0,
                        col0: 0,
                        rows: r1 - r0,
                        cols,
                    },
                    &f32_bytes(&band.sum),
                ),
            };
            let sent = msg.len();
            self.comm
                .exchange(tag, vec![(0, msg)], &[], timeout, &shape.what)?;
            Ok((None, 0, sent))
        } else {
            Ok((None, 0, 0))
        }
    }

    /// Rank 0: the global filters on the sum (a failure becomes the frame's); returns the
    /// image and the filters' time.
    fn filter_sum(
        &mut self,
        shape: &Shape,
        image: Option<Vec<f32>>,
        band: &mut Band,
        mine: &mut Partial,
    ) -> (Option<Image>, u64) {
        if band.failure.is_some() {
            return (None, 0);
        }
        let (rows, cols) = (shape.rows, shape.cols);
        let data = image.unwrap_or_default();
        let t4 = self.now();
        let finished = match &mut self.finish {
            Some(f) => f.run(rows, cols, data).map(|(i, _)| i),
            None => Ok(Image {
                rows,
                cols,
                kind: ImageKind::LineIntegral,
                window: None,
                data,
            }),
        };
        let filter_ns = self.now() - t4;
        if self.finish.is_some() {
            self.span("mpi: global filter (rank 0)", t4, 0);
        }
        match finished {
            Ok(i) => (Some(i), filter_ns),
            Err(e) => {
                band.failure = Some(self.comm.failure(e.to_string()));
                mine.error = Some(e);
                (None, filter_ns)
            }
        }
    }

    /// Rank 0, the Dynamic policy: new weights for every device of the cluster when the ranks'
    /// devices finished unevenly for long enough.
    fn balance(&mut self, band: &Band) -> Option<Vec<f64>> {
        if band.failure.is_some() {
            return None;
        }
        let b = self.balancer.as_mut()?;
        let share = self.renderer.share().expect("shared");
        let t: Vec<Option<f64>> = march_of_all(&band.infos)
            .iter()
            .map(|t| t.map(|v| v as f64))
            .collect();
        if t.len() != share.weights.len() {
            return None;
        }
        let w = b.observe_times(&share.weights, &t)?;
        let total: f64 = w.iter().sum();
        Some(w.iter().map(|x| x / total).collect())
    }

    /// Rank 0's word to every rank: the frame's failure, if any, and new weights.
    fn share_status(
        &mut self,
        shape: &Shape,
        band: &Band,
        rebalance: Option<Vec<f64>>,
    ) -> Result<Status, ClusterError> {
        let (me, n) = (self.comm.rank(), self.comm.size());
        let tag = self.comm.next_tag();
        let timeout = self.comm.timeout;
        let t5 = self.now();
        let status = if me == 0 {
            let s = Status {
                failed: band.failure.clone(),
                rebalance,
            };
            let msg = encode(&s, &[]);
            self.comm.exchange(
                tag,
                (1..n).map(|r| (r, msg.clone())).collect(),
                &[],
                timeout,
                &shape.what,
            )?;
            s
        } else {
            // Longer than rank 0 waits for the others, so that rank 0 names a missing rank.
            let m = self
                .comm
                .exchange(tag, Vec::new(), &[0], 3 * timeout, &shape.what)?
                .remove(0);
            match decode::<Status>(&m)? {
                Ok((s, _)) => s,
                Err(f) => Status {
                    failed: Some(f),
                    rebalance: None,
                },
            }
        };
        self.span("mpi: status", t5, 0);
        Ok(status)
    }
}

/// March time of every device of the cluster (cluster order), from what each rank said.
fn march_of_all(infos: &[RankFrame]) -> Vec<Option<u64>> {
    infos
        .iter()
        .flat_map(|i| i.march_ns.iter().copied())
        .collect()
}
