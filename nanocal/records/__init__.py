"""Reading, validating and writing data records (CSV, Parquet, MATLAB ``.mat``).

A *record* is a table of uniformly sampled signals with a ``time_s`` column (contract, section
"Data files"):

* open-loop records: ``time_s, voltage_V, position_m``;
* closed-loop records: ``time_s, reference_m, position_m, voltage_V``;
* extra numeric columns (``position_y_m``, ``force_N``, ...) are kept and ignored.

Every rule below is enforced with :class:`~nanocal.errors.InputError` (exit code 2) whose message
is one line that starts with the file path (or the ``source`` name for in-memory data) and says
what is wrong and, where it helps, what to do:

* the file exists, is readable, not empty, not binary, UTF-8 text (a BOM is accepted; CRLF line
  endings are accepted, lone CRs mixed with LF are not; ``;``- or tab-separated files are refused
  with a hint);
* one header row with unique, non-empty names; the required columns of the kind are present;
* every cell is a finite number (empty cells, NaN, +/-inf and text are refused, naming the
  column and the first bad row: data rows count from 1, and for CSV the file line is given too),
  within ±:data:`MAX_ABS_VALUE` (also with ``generic``);
* at least :data:`MIN_ROWS` samples;
* time strictly increasing and uniformly sampled (see :func:`_check_time` for the tolerance);
* unit slips (unless ``generic``): ``|position_m|`` or ``|reference_m|`` above
  :data:`POSITION_LIMIT_M` and ``|voltage_V|`` above :data:`VOLTAGE_LIMIT_V`.

Where a message's hint names an option of :func:`read_record` (``generic``, ``mat_columns``,
``columns``, ``window``, ``resample``, ``time_unit``), the InputError carries it in ``parameter`` so
that the command layer can reword it with the CLI's option. :func:`read_record`'s reading options
(``columns``, ``time_unit``, ``position_unit``, ``voltage_unit``, ``resample``, ``window``, ``detrend``) are applied around these checks
as its docstring says, and listed in ``Record.processing``. :func:`check_sample_rate` refuses a
rate implausible for the model the record goes with (the caller knows the model).

Writing (:func:`write_record`) is deterministic: the same data give byte-identical CSV (shortest
round-trip float text, ``\n`` line endings) or Parquet files, written atomically and never over an
existing file unless asked.

The package's modules: ``core`` (the Record and the file rules' constants), ``checks`` (the validation
every format shares), ``readers`` (CSV with its dialects, Parquet, .mat), ``options`` (the reading
options and ``read_record``), ``frames`` (records from arrays and frames, and writing them) and
``loading`` (the public API's reader, paths taken for records, the sample-rate plausibility check).
"""

from nanocal.records.core import (CLOSED_COLUMNS, DETRENDS, KINDS, MAX_ABS_VALUE, MIN_ROWS, OPEN_COLUMNS,
                                  POSITION_LIMIT_M, RATE_FACTOR, READ_EXTENSIONS, RESAMPLE_MAX_JITTER, TIME_UNITS,
                                  POSITION_UNITS, VOLTAGE_UNITS,
                                  VOLTAGE_LIMIT_V, WRITE_EXTENSIONS, Record, required_columns)
from nanocal.records.frames import record_bytes, record_from_arrays, sha256_file, write_record
from nanocal.records.loading import as_record, as_records, check_sample_rate, lowest_natural_frequency_Hz, read
from nanocal.records.options import read_record
from nanocal.records.readers import DECIMALS, SEPARATORS, SIGNAL_COLUMNS, CsvDialect

__all__ = ["OPEN_COLUMNS", "CLOSED_COLUMNS", "MIN_ROWS", "POSITION_LIMIT_M", "VOLTAGE_LIMIT_V", "MAX_ABS_VALUE",
           "READ_EXTENSIONS", "WRITE_EXTENSIONS", "Record", "read_record", "record_from_arrays", "write_record",
           "sha256_file", "required_columns", "check_sample_rate", "lowest_natural_frequency_Hz", "read", "as_record",
           "as_records", "CsvDialect", "RATE_FACTOR", "TIME_UNITS", "POSITION_UNITS", "VOLTAGE_UNITS", "DETRENDS", "KINDS", "RESAMPLE_MAX_JITTER",
           "SIGNAL_COLUMNS", "SEPARATORS", "DECIMALS", "record_bytes"]
