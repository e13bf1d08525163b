# A pad whose hairs spring back fast: a hair recovers in ~3 ms instead of ~18 ms, so a
# finger stroked at 100-300 mm/s still fires nearly every hair it passes (one row of
# 2 mm pitch: 50-150 pulses a second per finger), and two or three fingers interleave
# their pulses, often overlapping. For the dense-train detector (spikes.method: train,
# docs/detector.md); everything else is the default pad, and the default keeps the
# seed's inverted U (Supp. Fig. 18).
version: 1
name: dense
description: default pad with fast-recovering hairs (dense and overlapping pulse trains)
hairs:
  recovery: 0.003
  variability: 0.3
