# cpu-kinetix's training, data levers and evaluation, scored as the model alone (no retrieval mix at
# inference: the paper's agent). Pick the suites on the command line, e.g. a plugin family:
#   flowdpt --plugin examples/plugins/hidden_rotation.py reproduce --recipe examples/plugins/model-alone.yaml \
#       --suites hidden-rotation --out runs/hidden-rotation
base: cpu-kinetix
name: model-alone
description: cpu-kinetix's settings with the model alone at evaluation (retrieval_lambda 0); suites from --suites
eval: {retrieval_lambda: 0}
