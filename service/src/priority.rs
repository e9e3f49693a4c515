//! Thread priorities: background housekeeping (the dead-node listing) runs at the lowest
//! priority, so it never delays the serving loop on a shared core; the model's compute threads
//! can run in the idle scheduling class (`ComputePriority::Idle`). A nice value does not do
//! that for them (measured in tests/tests/head_of_line.rs: B's health p99 beside a slow A
//! 2.4-4.8 ms with nice 10 against 2.8-5.3 ms without, four runs each): the kernel's EEVDF
//! scheduler lets the running thread finish its slice whatever the woken thread's nice value,
//! while a woken normal thread preempts an idle-class one at once.

use crate::config::ComputePriority;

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

/// Puts the calling thread into `priority`'s scheduling class (no privilege needed for either).
pub fn set_this_thread(priority: ComputePriority) -> std::io::Result<()> {
    let policy = match priority {
        ComputePriority::Normal => return Ok(()),
        ComputePriority::Idle => libc::SCHED_IDLE,
    };
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid sched_param that outlives the call; pid 0 is the calling
    // thread (Linux schedules threads, so this changes this thread's class alone).
    #[allow(unsafe_code)]
    let r = unsafe { libc::sched_setscheduler(0, policy, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// [`set_this_thread`], logging (not failing) where the system refuses: a model at the default
/// priority still serves.
pub fn set_this_thread_or_warn(priority: ComputePriority, thread: &str) {
    if let Err(e) = set_this_thread(priority) {
        tracing::warn!(error = %e, thread, ?priority, "cannot set the compute priority");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn this_thread_policy() -> i32 {
        // SAFETY: sched_getscheduler takes no pointers; pid 0 is the calling thread.
        #[allow(unsafe_code)]
        unsafe {
            libc::sched_getscheduler(0)
        }
    }

    #[test]
    fn idle_priority_moves_only_the_calling_thread() {
        let (idle, its_child) = std::thread::spawn(|| {
            set_this_thread(ComputePriority::Idle).expect("SCHED_IDLE");
            let child = std::thread::spawn(this_thread_policy).join().expect("join");
            (this_thread_policy(), child)
        })
        .join()
        .expect("join");
        assert_eq!(idle, libc::SCHED_IDLE);
        // A thread it starts inherits the class (Linux copies it at clone); the test's own
        // thread, which spawned the idle one, keeps the normal class.
        assert_eq!(its_child, libc::SCHED_IDLE);
        assert_eq!(this_thread_policy(), libc::SCHED_OTHER);
        set_this_thread(ComputePriority::Normal).expect("normal is a no-op");
        assert_eq!(this_thread_policy(), libc::SCHED_OTHER);
    }
}
