"""The README's "Bring your own estimator" example: the newest sample received plus half the master's motion since
that sample's command (JIGSAWS' static gain), with a variance that grows with the sample's age.

    tikf reproduce --estimator examples/estimators/newest_plus_motion.py:NewestPlusMotion
"""

import numpy as np

MASTER_POS = {"mtm_left": slice(0, 3), "mtm_right": slice(19, 22)}  # in a 38-value master row
PSM_POS = {"left": slice(0, 3), "right": slice(19, 22)}  # in a 38-value PSM row


class NewestPlusMotion:
    name = "newest_plus_motion"

    def start(self, trial, model):
        self.sides = trial.sides
        self.master = {s: MASTER_POS[model.instruments[s].mtm] for s in trial.sides}  # who drives whom
        self.commands = {0: trial.initial_mtm}
        self.newest = (0, 0, trial.initial_psm)  # (its own tick, its echo, its row)

    def on_command(self, seq, row):
        self.commands[seq] = row

    def on_sample(self, sample):
        if sample.seq > self.newest[0]:
            self.newest = (sample.seq, sample.echo, sample.row)

    def tick(self, k):
        j, echo, row = self.newest
        out = {}
        for s in self.sides:
            m = self.master[s]
            now = row[PSM_POS[s]] + 0.5 * (self.commands[k][m] - self.commands[echo][m])
            out[s] = {"now": now, "var": np.full(3, 1e-8 * (1 + k - j))}
        return out
