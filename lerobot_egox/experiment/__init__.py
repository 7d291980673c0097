"""``egox-experiment``: the EgoX paper's Fig. 3 and Fig. 4 protocol in simulation, through the stock CLIs.

``plans`` (budgets, seeds, costs), ``stages`` (the protocol as keyed command lines), ``runner`` (caching, resuming,
progress), ``results`` (rows, intervals, tables, videos), ``figures`` (Fig. 3 and Fig. 4).
"""
