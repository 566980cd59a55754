"""The MLflow pyfunc of a registered d2t2 policy ("models from code").

MLflow stores this file itself (never a pickled object) next to the policy bundle artifact, and
runs it when ``mlflow.pyfunc.load_model(uri)`` loads a version. It is MLflow's entry point, so it
imports ``mlflow.pyfunc``; everything else lives in :mod:`d2t2.serving.predict` (the predict input and
output are documented there and in docs/tracking.md).
"""

import mlflow.pyfunc
import pandas as pd
from mlflow.models import set_model

# d2t2 (torch) is imported when MLflow loads a version, not each time it runs this file
# (it does so to log one).


class D2T2Policy(mlflow.pyfunc.PythonModel):
    def load_context(self, context):
        from d2t2.bundle import load_bundle
        from d2t2.serving import bundle_spaces

        # Safetensors + JSON manifest only: load_bundle refuses anything pickled.
        self.bundle = load_bundle(context.artifacts["bundle"])
        self.spaces = bundle_spaces(self.bundle.manifest)

    def predict(self, context, model_input: pd.DataFrame, params=None):
        from d2t2.serving import parse_histories, predict_actions

        return predict_actions(self.bundle, parse_histories(model_input, self.spaces))


set_model(D2T2Policy())
