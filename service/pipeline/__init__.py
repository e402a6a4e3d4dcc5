"""Matching pipeline, one module per step (after Pandora's layout):

- ``volume``: banded cost volumes (H x W x K with a per-pixel offset)
- ``pyramid``: image pyramid and per-level plan
- ``matching_cost``: cost functions (NCC now, learned similarity later) behind one interface
- ``intervals``: interval propagation from one level to the next
- ``sgm``: semi-global optimisation on banded volumes
- ``disparity``: winner-take-all and sub-pixel refinement
- ``validation``: left-right check and occlusion
- ``filters``: median filter
- ``matcher``: the multi-resolution driver (row strips bound the memory)
"""
