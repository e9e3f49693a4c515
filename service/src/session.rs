//! Sessions: one per client episode stream, holding the step counter, the ensembler and the
//! model's per-session state. Created at episode start, released on episode end, on client
//! death or after the idle timeout.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use samtm_shm_schemas::ResponseHeader;

use crate::ensembler::{EnsembleError, EnsembleParams, Ensembler};

/// A copy of the last step a session answered with an action: a client whose timeout fired
/// before the answer came sends the same step again and gets this, unchanged.
#[derive(Debug, Default)]
pub struct LastReply {
    /// The step it answered (None before the first answer).
    pub step: Option<u64>,
    /// The reply's header.
    pub header: ResponseHeader,
    /// The reply's slice (action, chunk, tracks); its capacity is kept from step to step.
    pub body: Vec<u8>,
}

impl LastReply {
    /// Keeps a copy of the reply to `header.step_index`.
    pub fn store(&mut self, header: &ResponseHeader, body: &[u8]) {
        self.step = Some(header.step_index);
        self.header = *header;
        self.body.clear();
        self.body.extend_from_slice(body);
    }

    /// The copy, if it answered `step`.
    pub fn of(&self, step: u64) -> Option<(&ResponseHeader, &[u8])> {
        (self.step == Some(step)).then_some((&self.header, self.body.as_slice()))
    }
}

/// One session.
#[derive(Debug)]
pub struct Session<S> {
    /// Client-chosen id.
    pub id: u64,
    /// Episode id of the current episode.
    pub episode_id: u64,
    /// `UniqueClientId` value of the client port that opened it.
    pub origin: u128,
    /// Step index of the episode's first step.
    pub first_step: u64,
    /// Step index of the last step served (None before the first).
    pub last_step: Option<u64>,
    /// Sampling seed for this episode.
    pub seed: u64,
    /// Chunks and their ensemble.
    pub ensembler: Ensembler,
    /// Model state (history).
    pub state: S,
    /// Last request time.
    pub last_active: Instant,
    /// Distinguishes this start of the session from earlier ones under the same id (a step
    /// still running for an earlier start must not touch this one).
    pub generation: u64,
    /// The last answer, for a resend of its step.
    pub last_reply: LastReply,
}

impl<S> Session<S> {
    /// Forgets that `step` was received (it failed before an answer): the client may send the
    /// same step index again. Does nothing unless `step` is the last one recorded.
    pub fn unrecord(&mut self, step: u64) {
        if self.last_step == Some(step) {
            self.last_step = if step > self.first_step {
                Some(step - 1)
            } else {
                None
            };
        }
    }

    /// Whether the model must run for `step` (every s steps from the episode's first step).
    pub fn is_query_step(&self, step: u64) -> bool {
        (step - self.first_step).is_multiple_of(self.ensembler.params().period as u64)
    }

    /// Whether `step`, between queries, is at most `lookback` steps before the next query:
    /// its frame then belongs to that query's window and must enter the history (training
    /// windows are consecutive frames, whatever the serving period).
    pub fn needs_observe(&self, step: u64, lookback: usize) -> bool {
        let period = self.ensembler.params().period as u64;
        let into = (step - self.first_step) % period;
        into != 0 && period - into <= lookback as u64
    }

    /// Whether `step` runs the model: a query, or a frame the next query's window holds.
    pub fn needs_model(&self, step: u64, lookback: usize) -> bool {
        self.is_query_step(step) || self.needs_observe(step, lookback)
    }
}

/// Why a session operation failed.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// No such session.
    #[error("no session {0}; start an episode first")]
    Unknown(u64),
    /// The table is full.
    #[error("{0} sessions are open, the most this service allows")]
    Full(usize),
    /// Bad overrides.
    #[error(transparent)]
    Params(#[from] EnsembleError),
    /// The step is not the one after the last (a resend of the last one is
    /// [`SessionError::Resent`]).
    #[error(
        "step {got} out of order: expected {expected} (continue from it, or restart the episode)"
    )]
    OutOfOrder {
        /// Got.
        got: u64,
        /// Expected.
        expected: u64,
    },
    /// The step is the last one received again: a resend (its answer may have come after the
    /// client's timeout, or it may still be running).
    #[error("step {0} was received before")]
    Resent(u64),
}

/// All sessions.
#[derive(Debug)]
pub struct SessionTable<S> {
    sessions: HashMap<u64, Session<S>>,
    max: usize,
    alive_scratch: Vec<u128>,
    starts: u64,
}

impl<S: Default> SessionTable<S> {
    /// An empty table for at most `max` sessions.
    pub fn new(max: usize) -> Self {
        Self {
            sessions: HashMap::with_capacity(max),
            max,
            alive_scratch: Vec::with_capacity(64),
            starts: 0,
        }
    }

    /// Open sessions.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// True when no session is open.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    /// (Re)starts session `id` at `step` with these parameters.
    #[allow(clippy::too_many_arguments)] // the session's start parameters, each named at the one call site
    pub fn start(
        &mut self,
        id: u64,
        episode_id: u64,
        origin: u128,
        step: u64,
        seed: u64,
        params: EnsembleParams,
        now: Instant,
    ) -> Result<&mut Session<S>, SessionError> {
        if !self.sessions.contains_key(&id) && self.sessions.len() >= self.max {
            return Err(SessionError::Full(self.max));
        }
        let ensembler = Ensembler::new(params)?;
        self.starts += 1;
        let session = Session {
            id,
            episode_id,
            origin,
            first_step: step,
            last_step: None,
            seed,
            ensembler,
            state: S::default(),
            last_active: now,
            generation: self.starts,
            last_reply: LastReply::default(),
        };
        self.sessions.insert(id, session);
        self.sessions.get_mut(&id).ok_or(SessionError::Unknown(id))
    }

    /// Looks up session `id` for `step`, checking the step order.
    pub fn get_for_step(
        &mut self,
        id: u64,
        step: u64,
        now: Instant,
    ) -> Result<&mut Session<S>, SessionError> {
        let session = self
            .sessions
            .get_mut(&id)
            .ok_or(SessionError::Unknown(id))?;
        // saturating: a step index near u64::MAX must be answered with an error, never overflow
        let expected = session
            .last_step
            .map_or(session.first_step, |s| s.saturating_add(1));
        if session.last_step == Some(step) {
            return Err(SessionError::Resent(step));
        }
        if step != expected {
            return Err(SessionError::OutOfOrder {
                got: step,
                expected,
            });
        }
        session.last_active = now;
        Ok(session)
    }

    /// Sessions not in `queued` whose next step runs the model (`lookback` as in
    /// [`Session::needs_observe`]): the ones a batch may still wait for.
    pub fn due_excluding(&self, lookback: usize, queued: impl Fn(u64) -> bool) -> usize {
        self.sessions
            .values()
            .filter(|s| !queued(s.id))
            .filter(|s| {
                let next = s.last_step.map_or(s.first_step, |t| t.saturating_add(1));
                s.needs_model(next, lookback)
            })
            .count()
    }

    /// Mutable access by id.
    pub fn get_mut(&mut self, id: u64) -> Option<&mut Session<S>> {
        self.sessions.get_mut(&id)
    }

    /// Ends session `id`; true if it existed.
    pub fn remove(&mut self, id: u64) -> bool {
        self.sessions.remove(&id).is_some()
    }

    /// Releases sessions idle for longer than `timeout`; returns how many.
    pub fn expire_idle(&mut self, now: Instant, timeout: Duration) -> usize {
        let before = self.sessions.len();
        self.sessions
            .retain(|_, s| now.duration_since(s.last_active) <= timeout);
        before - self.sessions.len()
    }

    /// Releases sessions whose client is not among the ids `list_alive` reports.
    pub fn release_dead(&mut self, list_alive: impl FnOnce(&mut Vec<u128>)) -> usize {
        self.alive_scratch.clear();
        list_alive(&mut self.alive_scratch);
        let alive = &self.alive_scratch;
        let before = self.sessions.len();
        self.sessions.retain(|_, s| alive.contains(&s.origin));
        before - self.sessions.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> EnsembleParams {
        EnsembleParams {
            chunk: 4,
            period: 2,
            action_dim: 1,
            decay: 0.0,
        }
    }

    #[test]
    fn steps_must_follow_each_other() {
        let mut t = SessionTable::<()>::new(2);
        let now = Instant::now();
        t.start(1, 0, 7, 5, 0, params(), now).unwrap();
        assert!(t.get_for_step(1, 5, now).unwrap().is_query_step(5));
        t.get_mut(1).unwrap().last_step = Some(5);
        assert!(matches!(
            t.get_for_step(1, 7, now),
            Err(SessionError::OutOfOrder { expected: 6, .. })
        ));
        assert!(!t.get_for_step(1, 6, now).unwrap().is_query_step(6));
        assert!(matches!(
            t.get_for_step(9, 0, now),
            Err(SessionError::Unknown(9))
        ));
    }

    #[test]
    fn a_failed_step_is_unrecorded_and_can_be_sent_again() {
        let mut t = SessionTable::<()>::new(2);
        let now = Instant::now();
        t.start(1, 0, 7, 5, 0, params(), now).unwrap();
        t.get_mut(1).unwrap().last_step = Some(5);
        t.get_mut(1).unwrap().last_step = Some(6); // step 6 received, then its batch failed
        t.get_mut(1).unwrap().unrecord(6);
        assert!(
            t.get_for_step(1, 6, now).is_ok(),
            "step 6 may be sent again"
        );
        // Only the last recorded step can be unrecorded; the first one leaves nothing.
        t.get_mut(1).unwrap().unrecord(3);
        assert_eq!(t.get_mut(1).unwrap().last_step, Some(5));
        t.get_mut(1).unwrap().last_step = Some(5);
        t.get_mut(1).unwrap().unrecord(5);
        assert_eq!(t.get_mut(1).unwrap().last_step, None);
        assert!(t.get_for_step(1, 5, now).is_ok());
        // An out-of-order step says what to do.
        let e = t.get_for_step(1, 9, now).unwrap_err().to_string();
        assert!(
            e.contains("expected 5") && e.contains("restart the episode"),
            "{e}"
        );
    }

    #[test]
    fn a_resent_step_is_told_apart_and_its_reply_kept() {
        let mut t = SessionTable::<()>::new(1);
        let now = Instant::now();
        t.start(1, 0, 7, 0, 0, params(), now).unwrap();
        t.get_mut(1).unwrap().last_step = Some(3);
        assert!(matches!(
            t.get_for_step(1, 3, now),
            Err(SessionError::Resent(3))
        ));
        assert!(matches!(
            t.get_for_step(1, 2, now),
            Err(SessionError::OutOfOrder { expected: 4, .. })
        ));
        let reply = &mut t.get_mut(1).unwrap().last_reply;
        assert!(reply.of(3).is_none());
        let header = ResponseHeader {
            step_index: 3,
            ..ResponseHeader::default()
        };
        reply.store(&header, &[1, 2, 3]);
        reply.store(&header, &[4, 5]);
        assert_eq!(
            reply.of(3).map(|(h, b)| (h.step_index, b)),
            Some((3, &[4u8, 5][..]))
        );
        assert!(reply.of(2).is_none());
    }

    #[test]
    fn the_frames_just_before_a_query_are_observed() {
        let mut t = SessionTable::<()>::new(1);
        let mut p = params();
        p.period = 4;
        p.chunk = 4;
        let s = t.start(1, 0, 7, 10, 0, p, Instant::now()).unwrap();
        // Queries at 10, 14; with a lookback of 1 only 13 is observed, with 2 also 12.
        let observed =
            |lookback| -> Vec<u64> { (10..16).filter(|&i| s.needs_observe(i, lookback)).collect() };
        assert_eq!(observed(0), Vec::<u64>::new());
        assert_eq!(observed(1), vec![13]);
        assert_eq!(observed(2), vec![12, 13]);
        assert_eq!(observed(9), vec![11, 12, 13, 15]);
        assert!(s.needs_model(14, 0) && !s.needs_model(13, 0) && s.needs_model(13, 1));
    }

    #[test]
    fn full_table_rejects_and_dead_clients_are_released() {
        let mut t = SessionTable::<()>::new(2);
        let now = Instant::now();
        t.start(1, 0, 7, 0, 0, params(), now).unwrap();
        t.start(2, 0, 8, 0, 0, params(), now).unwrap();
        assert!(matches!(
            t.start(3, 0, 9, 0, 0, params(), now),
            Err(SessionError::Full(2))
        ));
        assert_eq!(t.release_dead(|alive| alive.push(8)), 1);
        assert_eq!(t.len(), 1);
        assert_eq!(
            t.expire_idle(now + Duration::from_secs(10), Duration::from_secs(1)),
            1
        );
        assert!(t.is_empty());
    }
}
