"""The synthetic sensor world: procedural waterways seen by a camera and a 4D radar, standing in
for the real sensors and the WaterScenes dataset (``world.SyntheticWorld``; ``usv-train synth``)."""
