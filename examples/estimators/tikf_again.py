"""The built-in ``tikf`` estimator once more, as a given estimator (``--estimator``): an outside estimator of exactly
the built-in's cost, fed and published through the protocol's per-tick path — what ``benchmarks/sessions.py
--estimator`` measures the live estimator with.

    tikf demo --estimator examples/estimators/tikf_again.py:TikfAgain
"""

from tikf.estimators.builtin import Tikf


class TikfAgain(Tikf):
    name = "tikf_again"
