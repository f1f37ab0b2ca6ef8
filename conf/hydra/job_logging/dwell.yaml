# One line per event on stderr (results go to stdout); third-party loggers (Lightning,
# matplotlib, ...) only at WARNING and above unless verbose=true (pipeline.console).
version: 1
formatters:
  line:
    format: '[%(asctime)s %(levelname).1s] %(name)s: %(message)s'
    datefmt: '%H:%M:%S'
filters:
  quiet:
    (): pipeline.console.QuietFilter
handlers:
  console:
    class: logging.StreamHandler
    formatter: line
    filters: [quiet]
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: line
    filters: [quiet]
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
