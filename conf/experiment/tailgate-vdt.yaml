extends: tailgate
method: vdt
