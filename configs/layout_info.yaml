# retouch-rl layout-info: describe a tactile layout.
# layout: a built-in layout name (retouch_rl/layouts/<name>.yaml) or a path to a .yaml/.json file.
layout: retouch_sim_hand
