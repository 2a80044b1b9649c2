"""Given estimators that misbehave on purpose, for the tests (``tests/bad_estimator.py:Bad`` and its kin): each
answers ``now`` = (0.1, 0.2, 0.3) m with a 1e-6 m² variance, except on ticks 10–19, where ``Bad`` raises,
``BadShape`` answers two numbers and ``BadNan`` a NaN; ``Slow`` spends 2 ms of CPU on every tick."""

import time


class Bad:
    name = "bad"
    mode = "raise"

    def start(self, trial, model):
        self.sides = trial.sides

    def on_command(self, seq, row):
        pass

    def on_sample(self, sample):
        pass

    def tick(self, k):
        if 10 <= k < 20:
            if self.mode == "raise":
                raise RuntimeError("diverged")
            if self.mode == "shape":
                return {s: {"now": [0.0, 0.0]} for s in self.sides}
            if self.mode == "nan":
                return {s: {"now": [0.0, float("nan"), 0.0]} for s in self.sides}
        if self.mode == "slow":
            t = time.thread_time()
            while time.thread_time() - t < 0.002:
                pass
        return {s: {"now": [0.1, 0.2, 0.3], "var": [1e-6] * 3} for s in self.sides}


class BadShape(Bad):
    mode = "shape"


class BadNan(Bad):
    mode = "nan"


class Slow(Bad):
    mode = "slow"
