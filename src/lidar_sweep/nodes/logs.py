"""What the nodes log of a device's troubles and text: throttled with a count of what was held back, and with
the device's control characters escaped. (Their own one-line warnings use rospy's ``log*_throttle``; this is
for messages that repeat with news in them: how many were not logged.)"""
import time


class Throttle:
    """At most ``burst`` messages at once and ``rate`` a second after that; says how many it held back."""

    def __init__(self, burst=20, rate=1.0, clock=None):
        self.burst, self.rate = burst, rate
        self.clock = time.monotonic if clock is None else clock
        self.tokens, self.last, self.held = float(burst), self.clock(), 0

    def allow(self):
        """Whether a message may go now (one not allowed is counted as held back)."""
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens < 1.0:
            self.held += 1
            return False
        self.tokens -= 1.0
        return True

    def let_through(self, text):
        """``text`` (with the count held back since the last one let through) or None to hold it back."""
        if not self.allow():
            return None
        held, self.held = self.held, 0
        return text + (" (%d more like it not logged)" % held if held else "")

    def log(self, logger, text):
        """``logger(text)`` where let_through lets it go; whether it did."""
        text = self.let_through(text)
        if text is not None:
            logger(text)
        return text is not None


def printable(text):
    """A device's text with control characters shown as escapes, so they reach no terminal raw."""
    return "".join(c if c.isprintable() else "\\x%02x" % ord(c) if ord(c) < 256 else "\\u%04x" % ord(c)
                   for c in text)
