# A sample tactile layout: your own hand's skin, for `layout=examples/my_hand.yaml`.
# Copy it and edit it to match your sensor. The policy's shapes fix 5 fingers of 120 taxels each;
# the grid, the pitch, the patches and which taxel belongs to which patch are yours to choose.
# Taxel j = row * cols + col, row 0 at the distal tip, col 0 on the pad's left.
# Each patch map is a grid of letters, one per taxel: the first letter of a patch name.
name: my_hand
fingers: [thumb, index, middle, ring, little]
grid: [10, 12]           # rows, cols: a wider, shorter pad than the built-in 12 x 10
pitch_mm: [1.8, 1.5]     # row and column spacing
patches: [tip, center, base, left, right]
finger_maps: [WIDE, WIDE, WIDE, NARROW, NARROW]
patch_maps:
  WIDE: |
    tttttttttttt
    tttttttttttt
    llllccccrrrr
    llllccccrrrr
    llllccccrrrr
    llllccccrrrr
    llllccccrrrr
    llllccccrrrr
    bbbbbbbbbbbb
    bbbbbbbbbbbb
  NARROW: |
    tttttttttttt
    tttttttttttt
    tttttttttttt
    lllccccccrrr
    lllccccccrrr
    lllccccccrrr
    lllccccccrrr
    bbbbbbbbbbbb
    bbbbbbbbbbbb
    bbbbbbbbbbbb
