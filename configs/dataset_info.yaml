# retouch-rl dataset-info: describe a demonstration dataset.
data:           # the dataset to read
  dir: null     # its folder (written by `retouch-rl collect` or an import)
verify: false   # true: full read checking for unknown files, every file's crc32 and NaN in taxels/actions/proprio
