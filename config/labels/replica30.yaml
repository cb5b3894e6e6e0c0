# The Replica 30-class label set of Menini et al. / SenFuNet (names as their replica_names(), colours
# their palette's first 30 entries, entry 0 black). An alternative label map for Replica:
# `replay --label-map replica30`, `convert replica --label-map replica30`, `convert-gt replica --label-map replica30`.
classes:
  - {id: 0, name: undefined, color: [0, 0, 0]}
  - {id: 1, name: beanbag, color: [174, 199, 232]}
  - {id: 2, name: bed, color: [255, 127, 14]}
  - {id: 3, name: bike, color: [255, 187, 120]}
  - {id: 4, name: book, color: [44, 160, 60]}
  - {id: 5, name: cabinet, color: [152, 223, 138]}
  - {id: 6, name: ceiling, color: [214, 39, 40]}
  - {id: 7, name: chair, color: [255, 152, 150]}
  - {id: 8, name: clothing, color: [148, 103, 189]}
  - {id: 9, name: container, color: [197, 176, 213]}
  - {id: 10, name: curtain, color: [140, 86, 75]}
  - {id: 11, name: cushion, color: [196, 156, 148]}
  - {id: 12, name: door, color: [227, 119, 194]}
  - {id: 13, name: floor, color: [247, 182, 210]}
  - {id: 14, name: indoor-plant, color: [123, 126, 129]}
  - {id: 15, name: lamp, color: [195, 200, 205]}
  - {id: 16, name: refrigerator, color: [188, 189, 34]}
  - {id: 17, name: rug, color: [215, 219, 141]}
  - {id: 18, name: shelf, color: [23, 190, 207]}
  - {id: 19, name: sink, color: [158, 218, 229]}
  - {id: 20, name: sofa, color: [57, 59, 121]}
  - {id: 21, name: stair, color: [82, 84, 163]}
  - {id: 22, name: structure, color: [107, 110, 207]}
  - {id: 23, name: table, color: [140, 162, 82]}
  - {id: 24, name: tv-screen, color: [181, 207, 107]}
  - {id: 25, name: tv-stand, color: [206, 219, 156]}
  - {id: 26, name: wall, color: [140, 109, 49]}
  - {id: 27, name: wall-cabinet, color: [189, 158, 57]}
  - {id: 28, name: wall-decoration, color: [231, 186, 82]}
  - {id: 29, name: window, color: [231, 203, 148]}
