extends: gambling
method: iql
