extends: gambling
method: vdt
