"""Learned cost fusion (after CBMV, Batsos et al. CVPR 2018): a small classifier over several
matching costs and their confidences gives the matching probability of each candidate cell.

Per cell (pixel, candidate disparity inside its interval) the inputs are, for every base cost
(zero-mean NCC at the card's windows, census at its census windows, those NCC volumes aggregated
by SGM where the card says so, and the model's cosine cost unless the spec leaves it out, when
the feature network never runs; ``spec.FusionSpec``):

- the cell's cost, in [0, 1];
- the cell's cost minus the pixel's best cost in its band (0 at the pixel's winner);
- the pixel's margin: the best cost at least two disparities away from the winner minus the
  winner's cost (a peak-ratio confidence; 1 when the band has no such cell);

and per pixel of the left view: the grey gradient magnitude, the grey standard deviation over
5 x 5 and the distance to the nearest strong grey edge (clipped at ``EDGE_DISTANCE_CLIP`` px,
divided by it), and where the spec asks (``FusionSpec.noise_input``) the share of that standard
deviation the pair's sensor noise explains (``noise.pair_noise``); per cell, its place between the
lowest and highest winners nearby of the last cost (the cosine, or the last aggregated cost where
the spec reads no cosine, as the shipped ``fusion`` does) and the right image's edge distance at
x - d (``inputs.fusion_inputs``). The classifier is an ONNX graph
shipped with the model (``fusion`` in its card); it reads ``inputs`` (F, N) float32 (one input
per row, one cell per column) and writes ``logits`` (N,). The cost is the match's negative
log-likelihood, -log sigmoid(logit), clipped and scaled (``NLL_SCALE``, ``NLL_CLIP``).

``fusion_inputs`` is the one definition of these inputs: the training of the classifier
(``training.fusion``) calls it on the same banded volumes the matcher computes.

A strip's inputs read rows beyond it: the aggregated volumes' vertical paths and the winner-range
window. Told the strips of a level (``cost.FusedCost.plan_rows``), the cost gives each strip the
inputs of one pass over the level: the aggregated inputs' vertical paths enter with their state
from a downward and an upward scan ahead, and each strip's inputs are computed on the rows the
window reads too.

The package: ``inputs`` (the classifier's inputs, the one training/serving contract), ``spec``
(what a classifier reads, as its card records it) and ``cost`` (the fused cost); the memory it
takes is counted with the matcher's (``service.pipeline.memory``).
"""
