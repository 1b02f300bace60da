-- wrk script of bench/bench_load.py: one request, an optional cap, a JSON summary.
--
-- Environment:
--   WRK_METHOD          GET or POST (default POST)
--   WRK_BODY_FILE       file holding the JSON body of a POST
--   WRK_PER_THREAD      stop each thread after this many responses (default: no cap;
--                       wrk's -d bounds the run in time either way)
--   WRK_DONE_DIR        with a cap: each thread that reached it creates a file here
--                       (wrk itself waits out -d; the caller then stops it with SIGINT)
-- done() prints one line "WRK_JSON {...}": requests, duration (us), errors, and the
-- latency percentiles (us) of every response.

local method = os.getenv("WRK_METHOD") or "POST"
local body = nil
local body_file = os.getenv("WRK_BODY_FILE")
if body_file then
  local f = assert(io.open(body_file, "rb"))
  body = f:read("*a")
  f:close()
end
local per_thread = tonumber(os.getenv("WRK_PER_THREAD") or "")
local done_dir = os.getenv("WRK_DONE_DIR")
local threads = 0

function setup(thread)
  thread:set("id", threads)
  threads = threads + 1
end

wrk.method = method
wrk.body = body
wrk.headers["Content-Type"] = "application/json"

local answered = 0

if per_thread then
  function response(status, headers, resp_body)
    answered = answered + 1
    if answered == per_thread then
      if done_dir then
        local f = io.open(done_dir .. "/thread-" .. tostring(id), "w")
        if f then f:close() end
      end
      wrk.thread:stop()
    end
  end
end

function done(summary, latency, requests)
  local e = summary.errors
  local p = {}
  for _, q in ipairs({50, 90, 99, 99.9}) do
    p[#p + 1] = string.format('"%s": %d', tostring(q), latency:percentile(q))
  end
  io.write(string.format(
    'WRK_JSON {"requests": %d, "duration_us": %d, "bytes": %d, '
      .. '"errors": {"connect": %d, "read": %d, "write": %d, "status": %d, "timeout": %d}, '
      .. '"latency_us": {%s, "max": %d, "mean": %.1f}}\n',
    summary.requests, summary.duration, summary.bytes,
    e.connect, e.read, e.write, e.status, e.timeout,
    table.concat(p, ", "), latency.max, latency.mean))
end
