//! A test hook: one rank fails, hangs or exits at a frame. The library acts out only the
//! failure; hanging and exiting are the caller's (the library never ends the process).

/// A test hook (`DRR_MPI_FAULT` in the CLI): this rank fails, hangs or exits at a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fault {
    pub rank: usize,
    /// Frame number, counting the warm-up frame as 0.
    pub frame: u64,
    pub kind: FaultKind,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaultKind {
    /// Reports an error (the others report the rank's failure).
    Fail,
    /// Stops answering (the others time out naming it): `render_view` returns
    /// [`ClusterError::Injected`](super::ClusterError::Injected) and the caller stops.
    Hang,
    /// Exits at once, without a word (under MPI, mpirun ends the job and names it):
    /// `render_view` returns [`ClusterError::Injected`](super::ClusterError::Injected) and the
    /// caller exits.
    Exit,
}

impl Fault {
    /// `rank=R,frame=F,kind=fail|hang|exit`.
    pub fn parse(s: &str) -> Result<Fault, String> {
        let mut f = Fault {
            rank: 0,
            frame: 0,
            kind: FaultKind::Fail,
        };
        for kv in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| format!("`{kv}`: expected key=value"))?;
            match k {
                "rank" => f.rank = v.parse().map_err(|_| format!("rank `{v}`"))?,
                "frame" => f.frame = v.parse().map_err(|_| format!("frame `{v}`"))?,
                "kind" => {
                    f.kind = match v {
                        "fail" => FaultKind::Fail,
                        "hang" => FaultKind::Hang,
                        "exit" => FaultKind::Exit,
                        _ => return Err(format!("kind `{v}`: fail, hang or exit")),
                    }
                }
                _ => return Err(format!("unknown key `{k}` (rank, frame, kind)")),
            }
        }
        Ok(f)
    }
}
