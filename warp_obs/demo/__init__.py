"""The demo: a synthetic BEHAVIOR episode (a table-top scene ray-cast by Warp for the three R1Pro
cameras, written in the dataset's layout and encodings) and a preview picture of a fused cloud.
Depends on the core and on ``warp_obs.behavior``; nothing in the library depends on it."""
