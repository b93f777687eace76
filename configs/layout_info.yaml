# retouch-rl layout-info: describe a tactile layout.
layout: retouch_sim_hand  # a built-in layout name or a .yaml/.json file
