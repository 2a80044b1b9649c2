"""Plain-Python references that tests check the compiled kernels against."""

from __future__ import annotations

import numpy as np


class PyLaw:
    """The forward law learnt from echoes, written again in plain Python (the reference for the kernel): each command
    counted once when an echo resolves it, and the Kaplan–Meier estimate over them."""

    def __init__(self, M: int, memory: int):
        self.arrived, self.at_risk, self.M, self.memory, self.n = np.zeros(M + 1), np.zeros(M + 1), M, memory, 0
        self.arrived[0] = 1.0
        self.j = self.c = 0
        self.G = self._law()

    def learn(self, j: int, c: int, k: int) -> None:
        if not 0 <= c <= j <= k or j <= self.j:
            return
        jp, cp, self.j = self.j, self.c, j
        if c <= cp:
            return
        self.c = c
        self.arrived[min(j - c, self.M)] += 1
        for i in range(max(cp + 1, c - 1 - self.M), min(c - 1, jp) + 1):  # every command is sent in these tests
            self.at_risk[min(jp - i, self.M)] += 1
        self.n += 1
        if self.n >= self.memory:
            self.arrived, self.at_risk, self.n = self.arrived / 2, self.at_risk / 2, self.memory // 2

    def _law(self) -> np.ndarray:
        G, survive = np.zeros(self.M + 1), 1.0
        for l in range(self.M + 1):
            n = self.arrived[l:].sum() + self.at_risk[l:].sum()
            if n > 0:
                survive *= 1 - self.arrived[l] / n
            G[l] = 1 - survive
        return G


    def g(self, l: int) -> float:
        return 0.0 if l < 0 else self.G[min(l, self.M)]

    def weights(self, k: int, lo: int) -> dict[int, float]:
        """P(command m in force at tick k) for m in [lo, k] by the product formula, written out."""
        q = {}
        for i in range(lo + 1, k + 1):
            if i <= self.j:
                a = self.g(self.j - i)
                q[i] = (self.g(k - i) - a) / (1 - a) if 1 - a > 1e-12 else 0.0
            else:
                q[i] = self.g(k - i)
            q[i] = min(1.0, max(0.0, q[i]))
        w = {}
        for m in range(lo, k + 1):
            stay = np.prod([1 - q[i] for i in range(m + 1, k + 1)])
            w[m] = stay * (q[m] if m > lo else 1.0)
        return w
