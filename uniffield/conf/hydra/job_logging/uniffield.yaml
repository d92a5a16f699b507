# Logging of a uniffield run: Hydra's console and <run dir>/<subcommand>.log, plus
# - uniffield.out: what a subcommand reports (its summary, where its outputs are), printed plain
#   on the console and kept in the log file;
# - py.warnings: Python warnings (a skipped frame...) on stderr as Python prints them, and in the
#   log file;
# - uniffield.file: the log file only (the error that stopped a run; the console shows it on stderr);
# - libraries' chatter below WARNING is kept out (sentence-transformers' model-loading line).
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
  plain:
    format: '%(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
  report:
    class: logging.StreamHandler
    formatter: plain
    stream: ext://sys.stdout
  warnings:
    class: logging.StreamHandler
    formatter: plain
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
loggers:
  uniffield.out:
    level: INFO
    handlers: [report, file]
    propagate: false
  uniffield.file:
    level: INFO
    handlers: [file]
    propagate: false
  py.warnings:
    level: WARNING
    handlers: [warnings, file]
    propagate: false
  sentence_transformers:
    level: WARNING
disable_existing_loggers: false
