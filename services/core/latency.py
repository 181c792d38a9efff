"""How long a frame's commands take to act, on the frame clock: what the safety filter must allow for.

From a frame's exposure until the robots act on the commands made from it, they keep moving
under the commands already sent. The controller knows the first part of that time exactly for
every frame (its arrival less the frame's stamp), its own compute time from the frames before
(the tick runs after the latency is read), and learns the rest, controller to bridge, from the
bridge's acknowledgements. Both are wall-clock times; the controller's law and the robots'
motion run on the frame clock (``frame_time_s``), which a simulation may run faster than the
wall (``--speed 3``). The ratio of the two clocks is measured from the frames themselves, so the
same code is right for a real camera (ratio 1) and a sped-up simulation.

Stamps from another host are only as good as the clocks' synchronisation: an age below zero (a
camera clock ahead) counts as zero, and one beyond ``max_wall_s`` is capped (the bridge refuses
batches that old anyway).

Pure: the caller passes every time; no clock is read here.
"""

from __future__ import annotations

from collections import OrderedDict, deque


class LatencyEstimate:
    """Exposure-to-action latency of each frame, in frame-clock seconds."""

    def __init__(self, window_s: float = 2.0, acks_kept: int = 20, max_wall_s: float = 1.0):
        self.window_s = window_s
        self.max_wall_s = max_wall_s
        self.rate = 1.0  # frame-clock seconds per wall second (1 until measured)
        self._measured = False
        self._anchor: tuple[int, float] | None = None  # (stamp_ns, frame_time_s) the rate is measured from
        self._sent: OrderedDict[int, int] = OrderedDict()  # seq -> wall ns the batch was published
        self._transit: deque[float] = deque(maxlen=acks_kept)  # controller -> bridge, wall seconds
        self._compute: deque[float] = deque(maxlen=acks_kept)  # the controller's own, per frame, wall seconds

    @property
    def transit_s(self) -> float:
        """Controller to bridge (wall seconds): the largest of the recent acknowledgements."""
        return max(self._transit, default=0.0)

    @property
    def compute_s(self) -> float:
        """The controller's own time per frame, from reading the latency to publishing (wall
        seconds): the largest of the recent frames'. A millisecond or two on a quiet machine; on
        a loaded one, tens (a tick waiting for the CPU or the GIL), and the robots drive on
        meanwhile."""
        return max(self._compute, default=0.0)

    def computed(self, wall_s: float) -> None:
        """A frame's commands took ``wall_s`` from reading its latency to publishing them."""
        self._compute.append(min(max(wall_s, 0.0), self.max_wall_s))

    def frame(self, stamp_ns: int, frame_time_s: float, now_ns: int) -> float:
        """The latency (frame-clock seconds) of a frame stamped ``stamp_ns`` (wall) and
        ``frame_time_s`` (frame clock), arriving at ``now_ns`` (wall)."""
        if self._anchor is None:
            self._anchor = (stamp_ns, frame_time_s)
        else:
            s0, f0 = self._anchor
            wall = (stamp_ns - s0) * 1e-9
            frame = frame_time_s - f0
            if wall < 0 or frame < 0:  # a restarted camera or clock: measure again from here
                self._anchor = (stamp_ns, frame_time_s)
            elif wall >= self.window_s:
                ratio = frame / wall
                if 1e-3 < ratio < 1e3:
                    self.rate = 0.5 * (self.rate + ratio) if self._measured else ratio
                    self._measured = True
                self._anchor = (stamp_ns, frame_time_s)
        age = min(max((now_ns - stamp_ns) * 1e-9, 0.0), self.max_wall_s)
        return self.rate * min(age + self.compute_s + self.transit_s, self.max_wall_s)

    def sent(self, seq: int, now_ns: int) -> None:
        """A batch for frame ``seq`` was published at ``now_ns``."""
        self._sent[seq] = now_ns
        while len(self._sent) > 64:
            self._sent.popitem(last=False)

    def acked(self, seq: int, accepted_ns: int) -> None:
        """The bridge accepted frame ``seq``'s batch at ``accepted_ns`` (its wall clock)."""
        sent = self._sent.pop(seq, None)
        if sent is not None:
            self._transit.append(min(max((accepted_ns - sent) * 1e-9, 0.0), self.max_wall_s))
