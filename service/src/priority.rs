//! Thread priorities: background housekeeping (the dead-node listing) runs at the lowest
//! priority, so it never delays the serving loop on a shared core. (Lowering the model's
//! compute threads the same way was measured too, in tests/tests/head_of_line.rs: B's health
//! p99 beside a slow A 2.4-4.8 ms with nice 10 against 2.8-5.3 ms without, four runs each;
//! no clear effect, so it is not an option.)

/// Sets the calling thread's nice value to `nice` (0 = leave it; 1..=19 lower the priority,
/// which needs no privilege).
pub fn lower_this_thread(nice: i32) -> std::io::Result<()> {
    if nice == 0 {
        return Ok(());
    }
    // SAFETY: gettid and setpriority take no pointers and change only this thread's nice
    // value (Linux applies PRIO_PROCESS with a thread id to that thread alone).
    #[allow(unsafe_code)]
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, nice) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}
