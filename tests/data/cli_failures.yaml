# Bad `jsonwalker` invocations: each must end in one stderr line "jsonwalker: error: ...", a non-zero exit
# and no traceback (tests/test_cli_failures.py runs each in a subprocess, in an empty temporary folder).
#
#   id:      the test id
#   argv:    the arguments after `jsonwalker`
#   files:   files to create in that folder first: NAME: text (UTF-8), or NAME: {base64: ...} for bytes;
#            a NAME ending in "/" is an empty folder
#   expect:  a substring of the error line, or a list of substrings (all must appear)
#   status:  the exit status, when it must be a particular one (default: 2, a user error)
#   no_cuda: true to run the case with no GPU visible (CUDA_VISIBLE_DEVICES empty)
#   mlflow:  true where the case looks something up in the MLflow store: MLFLOW_TRACKING_URI is then a fresh
#            copy of a database holding one registered model, `walker`, with no versions and no aliases
#            (else it names a database file that does not exist yet)
#
# Keep cases cheap: each should fail before training, Ray or environment stepping start.

# -- usage ---------------------------------------------------------------------------------------------
- id: usage-unknown-command
  argv: [fly]
  expect: ["invalid choice: 'fly'", "jsonwalker --help"]

- id: usage-missing-required
  argv: [render]
  expect: "the following arguments are required: --out"

- id: train-needs-a-config-or-a-run
  argv: [train]
  expect: "train needs --config PRESET (or --resume RUN_ID: a run goes on with its own config)"

- id: train-resume-of-no-run-without-a-config
  argv: [train, --resume, abc123]
  mlflow: true
  expect: "no MLflow run with id 'abc123'"

# -- config files (train) ------------------------------------------------------------------------------
- id: config-missing-file
  argv: [train, --config, configs/nosuch.yaml]
  expect: "configs/nosuch.yaml: no such config file"

- id: config-is-a-folder
  argv: [train, --config, configs]
  files: {configs/: ""}
  expect: "configs: a folder, not a config file"

- id: config-invalid-yaml
  argv: [train, --config, configs/x.yaml]
  files:
    configs/x.yaml: "algo:\n  lr: 0.001\n gamma: 0.9\n"
  expect: ["configs/x.yaml, line 3", "invalid YAML"]

- id: config-unclosed-bracket
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "model:\n  hidden: [64, 64\n"
  expect: ["x.yaml, line 3", "invalid YAML"]

- id: config-duplicate-key
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "algo:\n  lr: 0.001\n  gamma: 0.9\n  lr: 0.002\n"
  expect: ["x.yaml, line 4", "duplicate key 'algo.lr'", "first given on line 2"]

- id: config-duplicate-section
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "algo:\n  lr: 0.001\ntrain:\n  seed: 1\nalgo:\n  gamma: 0.9\n"
  expect: ["x.yaml, line 5", "duplicate key 'algo'"]

- id: config-not-utf8
  argv: [train, --config, latin1.yaml]
  files:
    latin1.yaml: {base64: "YWxnbzoKICBuYW1lOiBjYWbpCg=="}   # "algo:\n  name: café\n" in Latin-1
  expect: ["latin1.yaml: not UTF-8", "0xe9"]

- id: config-not-a-mapping
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "- algo\n- train\n"
  expect: "x.yaml: the file must hold a mapping of sections"

- id: config-unknown-key
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "algo:\n  lr_rate: 0.1\n"
  expect: "x.yaml: unknown key 'algo.lr_rate'"

- id: config-wrong-type
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "algo:\n  epochs: many\n"
  expect: "'algo.epochs': expected int"

# -- --set overrides -------------------------------------------------------------------------------------
- id: override-without-equals
  argv: [train, --config, x.yaml, --set, algo.lr]
  files: {x.yaml: ""}
  expect: "override 'algo.lr': use KEY=VALUE"

- id: override-bad-yaml-value
  argv: [train, --config, x.yaml, --set, "algo.lr=[1,"]
  files: {x.yaml: ""}
  expect: ["override 'algo.lr=[1,'", "invalid YAML"]

- id: override-key-under-a-scalar
  argv: [train, --config, x.yaml, --set, algo.lr.x=1]
  files: {x.yaml: "algo:\n  lr: 0.001\n"}
  expect: ["override 'algo.lr.x=1'", "'algo.lr' is a setting", "not a section"]

- id: override-empty-value
  argv: [train, --config, x.yaml, --set, algo.lr=]
  files: {x.yaml: ""}
  expect: ["override 'algo.lr='", "no value for algo.lr"]

- id: override-unknown-key
  argv: [train, --config, x.yaml, --set, algo.lr_rate=0.1]
  files: {x.yaml: ""}
  expect: "override 'algo.lr_rate=0.1': unknown key 'algo.lr_rate'"

# -- value checks (validate) ---------------------------------------------------------------------------
- id: value-total-steps-zero
  argv: [train, --config, x.yaml, --set, train.total_steps=0]
  files: {x.yaml: ""}
  expect: "train.total_steps must be > 0"

- id: value-lr-negative
  argv: [train, --config, x.yaml]
  files: {x.yaml: "algo:\n  lr: -0.001\n"}
  expect: ["x.yaml", "algo.lr must be a finite number > 0"]

- id: value-lr-nan
  argv: [train, --config, x.yaml, --set, algo.lr=.nan]
  files: {x.yaml: ""}
  expect: "algo.lr must be a finite number > 0, not nan"

- id: value-max-episode-steps-zero
  argv: [train, --config, x.yaml, --set, env.max_episode_steps=0]
  files: {x.yaml: ""}
  expect: "env.max_episode_steps must be > 0"

- id: value-checkpoint-every-negative
  argv: [train, --config, x.yaml, --set, train.checkpoint_every=-1]
  files: {x.yaml: ""}
  expect: "train.checkpoint_every must be >= 0"

- id: max-minutes-negative
  argv: [train, --config, x.yaml, --max-minutes, "-5"]
  files: {x.yaml: ""}
  expect: "argument --max-minutes: must be >= 0"

- id: device-cuda-without-cuda
  argv: [train, --config, x.yaml, --serial, --set, train.device=cuda]
  files: {x.yaml: ""}
  no_cuda: true
  expect: ["train.device is cuda", "no CUDA device"]

# -- bodies --------------------------------------------------------------------------------------------
- id: bodies-unknown-split
  argv: [evaluate, --model, model.pt, --bodies, "paper-bipedal:tests"]
  expect: ["paper-bipedal:tests", "unknown split 'tests'", "train, valid, test"]

- id: bodies-unknown-dataset
  argv: [evaluate, --model, model.pt, --bodies, "no-such-set:train"]
  expect: "dataset 'no-such-set': not a bundled dataset"

- id: bodies-unknown-body
  argv: [bodies, show, robot, --out, robot.png]
  expect: ["robot: no such file, not a bundled body", "bipedal", "not a body of a bundled dataset"]

- id: bodies-invalid-json
  argv: [bodies, show, robot.json, --out, robot.png]
  files: {robot.json: "{\"Hull\": {\"DataType\": \"DynamicBody\",}\n"}
  expect: "robot.json: invalid JSON at line 1"

# -- models (evaluate, render) -----------------------------------------------------------------------
- id: model-missing-file
  argv: [evaluate, --model, runs/best.pt, --bodies, bipedal]
  expect: "no such file, run or model: runs/best.pt"

- id: model-is-a-folder
  argv: [evaluate, --model, checkpoints, --bodies, bipedal]
  files: {checkpoints/: ""}
  expect: "checkpoints: a folder, not a checkpoint file"

- id: model-garbage-file
  argv: [evaluate, --model, model.pt, --bodies, bipedal]
  files: {model.pt: "these are not the weights you are looking for\n"}
  expect: "model.pt: not a jsonwalker checkpoint"

- id: model-empty-file
  argv: [evaluate, --model, empty.pt, --bodies, bipedal]
  files: {empty.pt: ""}
  expect: "empty.pt: not a jsonwalker checkpoint"

- id: model-torch-file-not-a-checkpoint
  argv: [render, --model, weights.pt, --out, episode.gif]
  files:
    weights.pt: {base64: "gAKKCmz8nEb5IGqoUBkugAJN6QMugAJ9cQAoWBAAAABwcm90b2NvbF92ZXJzaW9ucQFN6QNYDQAAAGxpdHRsZV9lbmRpYW5xAohYCgAAAHR5cGVfc2l6ZXNxA31xBChYBQAAAHNob3J0cQVLAlgDAAAAaW50cQZLBFgEAAAAbG9uZ3EHSwR1dS6AAn1xAFgHAAAAd2VpZ2h0c3EBXXECKEc/8AAAAAAAAEdAAAAAAAAAAGVzLoACXXEALg=="}  # torch.save({"weights": [1.0, 2.0]})
  expect: "weights.pt: not a jsonwalker checkpoint"

- id: evaluate-episodes-zero
  argv: [evaluate, --model, model.pt, --bodies, bipedal, --episodes, "0"]
  expect: "argument --episodes: must be >= 1"

- id: render-steps-zero
  argv: [render, --out, episode.gif, --steps, "0"]
  expect: "argument --steps: must be >= 1"

- id: render-steps-not-a-number
  argv: [render, --out, episode.gif, --steps, many]
  expect: "argument --steps: expected an integer"

- id: render-unknown-video-format
  argv: [render, --out, episode.avi, --steps, "5"]
  expect: ".gif or .mp4"

- id: model-unknown-run-id
  argv: [evaluate, --model, 0123456789abcdef0123456789abcdef, --bodies, bipedal]
  mlflow: true
  expect: ["no such file, run or model: 0123456789abcdef0123456789abcdef", "no MLflow run"]

- id: model-unknown-logged-model
  argv: [evaluate, --model, "models:/m-0123456789abcdef0123456789abcdef", --bodies, bipedal]
  mlflow: true
  expect: ["models:/m-0123456789abcdef0123456789abcdef", "not found"]

- id: model-unknown-registered-model
  argv: [evaluate, --model, "models:/nosuch@champion", --bodies, bipedal]
  mlflow: true
  expect: ["models:/nosuch@champion", "name=nosuch not found"]

- id: model-unknown-alias
  argv: [render, --model, "models:/walker@champion", --out, episode.gif]
  mlflow: true
  expect: ["models:/walker@champion", "alias champion not found"]

# -- unbounded input: files that never end, counts that never finish (issue 36) -------------------------
- id: body-file-is-a-device
  argv: [bodies, show, /dev/zero, --out, body.png]
  expect: "/dev/zero: a device, not a regular file: only regular files are read"

- id: config-file-is-a-device
  argv: [train, --config, /dev/zero]
  expect: "/dev/zero: a device, not a regular file"

- id: evaluate-episodes-beyond-the-maximum
  argv: [evaluate, --model, zoo:table1-mlp, --episodes, "100000000"]
  expect: "argument --episodes: must be >= 1 and at most 10,000, got 100,000,000"

- id: render-steps-beyond-the-maximum
  argv: [render, --out, episode.gif, --steps, "1000000000"]
  expect: "argument --steps: must be >= 1 and at most 100,000"

- id: generate-per-count-beyond-the-maximum
  argv: [bodies, generate, --out, ds, --seed, "1", --per-count, "100000000"]
  expect: "argument --per-count: must be >= 1 and at most 1,000"

- id: config-episodes-beyond-the-maximum
  argv: [train, --config, x.yaml]
  files:
    x.yaml: "service:\n  valid_episodes: 100000000\n"
  expect: "x.yaml: service.valid_episodes must be at most 10,000 episodes per body, not 100,000,000"

# -- checked before the work, not after it (issue 36) --------------------------------------------------
- id: evaluate-out-in-a-missing-folder
  argv: [evaluate, --model, zoo:table1-mlp, --bodies, bipedal, --episodes, "1", --steps, "5", --out, nosuch/r.csv]
  expect: "--out 'nosuch/r.csv': no folder 'nosuch' (create it first)"

- id: evaluate-out-in-a-file
  argv: [evaluate, --model, zoo:table1-mlp, --bodies, bipedal, --episodes, "1", --steps, "5", --out, f/r.csv]
  files: {f: "not a folder"}
  expect: "--out 'f/r.csv': 'f' is not a folder"

- id: evaluate-out-of-an-unsupported-kind
  argv: [evaluate, --model, zoo:table1-mlp, --bodies, bipedal, --episodes, "1", --steps, "5", --out, r.txt]
  expect: "--out 'r.txt': use a .csv or .json file name"

- id: model-size-not-positive
  argv: [train, --serial, --config, x.yaml, --set, "model.hidden=[64, 0]"]
  files: {x.yaml: "train:\n  total_steps: 64\n"}
  expect: "x.yaml: model.hidden must be a list of at most 64 layer sizes from 1 to 65,536, not [64, 0]"

- id: model-lstm-negative
  argv: [train, --serial, --config, x.yaml, --set, "model.lstm=-1"]
  files: {x.yaml: "train:\n  total_steps: 64\n"}
  expect: "x.yaml: model.lstm must be from 0 (feed-forward) to 65,536, not -1"

- id: model-uri-of-an-unsupported-scheme
  argv: [evaluate, --model, "http://example.com/model.pt", --bodies, bipedal]
  expect: "http://example.com/model.pt: unsupported model URI scheme 'http:'"

- id: model-uri-of-a-file-folder
  argv: [evaluate, --model, "file:///tmp", --bodies, bipedal]
  mlflow: true
  expect: "file:///tmp: unsupported model URI scheme 'file:'"

- id: generate-split-outside-the-segments
  argv: [bodies, generate, --out, ds, --seed, "1", --segments, "1..3", --train, "1,2,5", --valid, "3", --test, ""]
  expect: "segment count 5 is in the train split but not in the segment counts (1..3): add it to --segments or take it out of --train"

- id: body-entry-name-with-terminal-control-characters
  argv: [bodies, show, b.json, --out, body.png]
  files: {b.json: '{"Hull\u001b[2K\rjsonwalker: ok": {"DataType": "Nope"}}'}
  expect: "b.json: entry 'Hull\\x1b[2K\\rjsonwalker: ok', field 'DataType': unknown DataType \"Nope\""
