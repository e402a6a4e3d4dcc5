"""Matching pipeline, one module per step (after Pandora's layout):

- ``volume``: banded cost volumes (H x W x K with a per-pixel offset)
- ``pyramid``: image pyramid and per-level plan
- ``matching_cost``: cost functions behind one interface (``base``): zero-mean NCC, the learned
  models' cosine and MLP similarities (``learned``), the census (``census``), hand-crafted costs
  (and the cosine where the card says so) fused by the model's classifier (``fused``)
- ``intervals``: interval propagation from one level to the next
- ``sgm``: semi-global optimisation on banded volumes
- ``disparity``: winner-take-all and sub-pixel refinement
- ``validation``: left-right check and occlusion
- ``filters``: median filter
- ``noise``: a pair's sensor noise against its texture, and the penalty factor it calls for
- ``kernels``: the compiled numba kernels beside the NumPy reference, and the switch
  (``DEEPSIM_KERNELS``); the steps call them, they import no step but in ``warmup``
- ``matcher``: the multi-resolution driver (row strips bound the strip work) and ``MatchConfig``,
  which checks itself when built

Below it: ``service.core`` (the request schema, the named choices), ``service.inference`` (the
shipped models) and ``service.io``. Nothing here imports the API, the jobs or the clients.
"""
