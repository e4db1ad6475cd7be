"""A plain progress bar on stderr for long offline work (no dependency; silent when disabled)."""
import sys
import time


class Progress:
    def __init__(self, enabled, stream=None, label="reading", interval=0.2):
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.label = label
        self.interval = interval
        self.total = 0
        self._last = 0.0
        self._started = 0.0
        self._shown = False

    def start(self, total):
        self.total = max(int(total), 1)
        self._started = time.monotonic()

    def update(self, done):
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < self.interval:
            return
        self._last = now
        fraction = min(max(done / self.total, 0.0), 1.0)
        width = 30
        filled = int(round(fraction * width))
        elapsed = now - self._started
        eta = elapsed * (1 - fraction) / fraction if fraction > 0 else 0.0
        self.stream.write("\r%s [%s%s] %3.0f%%  %.0f s left " % (self.label, "#" * filled, "." * (width - filled),
                                                                 100 * fraction, eta))
        self.stream.flush()
        self._shown = True

    def done(self):
        if self._shown:
            self.stream.write("\r" + " " * 60 + "\r")
            self.stream.flush()
            self._shown = False
