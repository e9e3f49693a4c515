"""How the evaluator executes the served gripper command (the action's last value).

The demos' gripper command is only ever open (+1) or closed (-1); an ensembled value between
them, while the chunks disagree on when to close (or, after a close, on whether it happened),
half-closes the fingers or loosens the grip. The modes:
- continuous: as served;
- binary: open (+1) or closed (-1) by its sign;
- open: a positive command fully open (+1), a negative one as served;
- latch: a relay with a dead band: the fingers close (-1) once the command falls under
  `close_below` and open (+1) once it rises over `open_above`; in between they stay as they
  are (an episode starts open).
"""

MODES = ("continuous", "binary", "open", "latch")


class GripperExecutor:
    """One episode's gripper execution in `mode` (MODES): a new one per episode (the latch's
    state starts open)."""

    def __init__(self, mode: str = "continuous", close_below: float = -0.5, open_above: float = 0.5):
        if mode not in MODES:
            raise ValueError(f"unknown gripper mode {mode!r} (one of {', '.join(MODES)})")
        if not -1.0 < close_below <= open_above < 1.0:
            raise ValueError(f"the latch needs -1 < close <= open < 1, not close {close_below}, open {open_above}")
        self.mode, self.close_below, self.open_above = mode, close_below, open_above
        self.closed = False

    def __call__(self, command: float) -> float:
        """The value to execute for the served `command` (in [-1, 1])."""
        if self.mode == "binary":
            return 1.0 if command >= 0.0 else -1.0
        if self.mode == "open":
            return 1.0 if command > 0.0 else command
        if self.mode == "latch":
            if command < self.close_below:
                self.closed = True
            elif command > self.open_above:
                self.closed = False
            return -1.0 if self.closed else 1.0
        return command


def latch_thresholds(text: str) -> tuple[float, float]:
    """`CLOSE,OPEN` (e.g. "-0.5,0.5") as two floats with -1 < CLOSE <= OPEN < 1."""
    try:
        close, open_ = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"expected CLOSE,OPEN (two numbers), not {text!r}") from None
    GripperExecutor("latch", close, open_)  # checks the range
    return close, open_
