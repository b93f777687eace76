# Tactile layout of retouch-rl's simulated hand: a 12 x 10 taxel pad on each fingertip.
# Taxel j = row * 10 + col; row 0 at the distal tip, col 0 on the pad's left.
# Patch maps are written as grids of patch letters: t(ip) c(enter) b(ase) l(eft) r(ight).
# The thumb has its own map ("T30"); the four other fingers share one ("T16"), as in the paper.
name: retouch_sim_hand
fingers: [thumb, index, middle, ring, little]
grid: [12, 10]
pitch_mm: [2.0, 1.6]
patches: [tip, center, base, left, right]
finger_maps: [T30, T16, T16, T16, T16]
patch_maps:
  T30: |
    tttttttttt
    tttttttttt
    tttttttttt
    tttttttttt
    llccccccrr
    llccccccrr
    llccccccrr
    llccccccrr
    llccccccrr
    llccccccrr
    bbbbbbbbbb
    bbbbbbbbbb
  T16: |
    tttttttttt
    tttttttttt
    tttttttttt
    lllccccrrr
    lllccccrrr
    lllccccrrr
    lllccccrrr
    lllccccrrr
    lllccccrrr
    bbbbbbbbbb
    bbbbbbbbbb
    bbbbbbbbbb
