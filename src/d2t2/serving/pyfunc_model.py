"""The MLflow pyfunc of a registered d2t2 policy ("models from code").

MLflow stores this file itself (never a pickled object) next to the policy bundle artifact, and
runs it when ``mlflow.pyfunc.load_model(uri)`` loads a version (``mlflow models serve`` does the
same). It is MLflow's entry point, so it imports ``mlflow.pyfunc``; everything else lives in
:mod:`d2t2.serving.predict` (the predict input and output are documented there and in
docs/tracking.md).
"""

import mlflow.pyfunc
import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.models import set_model
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE

# d2t2 (torch) is imported when MLflow loads a version, not each time it runs this file
# (it does so to log one).


class BadHistories(MlflowException):
    """A predict input d2t2 refuses, as MLflow's own error for a bad parameter value: MLflow's
    scoring server answers it with HTTP 400 and its message, where any other exception becomes
    a 400 "unexpected error" whose body carries the whole Python traceback.

    The scoring server also rewrites the message of an MlflowException raised in predict to
    start with the entire input (``Failed to predict data '<the DataFrame>'. \\nError: ...``),
    kilobytes over many lines for one long history. This one keeps the message it was made
    with, one line, for the HTTP answer as for an in-process caller."""

    def __init__(self, message: str) -> None:
        super().__init__(message, error_code=INVALID_PARAMETER_VALUE)

    @property
    def message(self) -> str:
        return self._message

    @message.setter
    def message(self, value: str) -> None:
        if "_message" not in self.__dict__:  # set once, by MlflowException.__init__
            self._message = value


class D2T2Policy(mlflow.pyfunc.PythonModel):
    def load_context(self, context):
        from d2t2.bundle import load_bundle
        from d2t2.serving import bundle_spaces

        # Safetensors + JSON manifest only: load_bundle refuses anything pickled.
        self.bundle = load_bundle(context.artifacts["bundle"])
        self.spaces = bundle_spaces(self.bundle.manifest)

    def predict(self, context, model_input: pd.DataFrame, params=None):
        from d2t2.errors import D2T2Error, first_line
        from d2t2.serving import parse_histories, predict_actions

        try:
            return predict_actions(self.bundle, parse_histories(model_input, self.spaces))
        except D2T2Error as err:
            raise BadHistories(first_line(err)) from None


set_model(D2T2Policy())
