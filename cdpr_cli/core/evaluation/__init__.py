"""How good an estimate is: error and consistency metrics against a reference (:mod:`.metrics`, paper
Tables 1–3), a measured reference aligned and associated as evo does it (:mod:`.reference`), and the
filter's innovations against what its angle sensors allow (:mod:`.innovations`).

Uses the estimators' results; no other part of the core uses it.
"""
