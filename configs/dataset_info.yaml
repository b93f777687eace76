# retouch-rl dataset-info: describe a demonstration dataset.
dir: null       # dataset folder
verify: false   # true: full read checking for unknown files, every file's crc32 and NaN in taxels/actions/proprio
