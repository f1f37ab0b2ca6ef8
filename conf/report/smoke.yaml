defaults:
  - paper
  - _self_
figure_formats: [png]   # tests and quick looks: the PDF copies take as long again to draw
