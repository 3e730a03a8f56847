//! Ground-truth record of one message on one channel route.

/// Ground truth of one message on one route.
#[derive(Debug, Clone, PartialEq)]
pub struct PacketRecord {
    pub route: usize,
    pub seq: u64,
    /// Sample time at the sender.
    pub stamp: f64,
    /// Scheduled delivery (NaN if dropped).
    pub due: f64,
    /// Actual delivery time (NaN if dropped or still in flight at the end).
    pub delivered: f64,
    pub dropped: bool,
    pub duplicate: bool,
    pub reordered: bool,
}

impl PacketRecord {
    pub const CSV_HEADER: &'static str = "seq,stamp,due,delivered,dropped,duplicate,reordered";

    pub fn csv_row(&self) -> String {
        let mut s = String::new();
        self.push_csv_row(&mut s, &mut zmij::Buffer::new());
        s
    }

    /// Append the row (no newline) to `line`.
    pub fn push_csv_row(&self, line: &mut String, num: &mut zmij::Buffer) {
        use crate::metrics::push_f64;
        line.push_str(itoa_u64(self.seq, &mut [0; 20]));
        for x in [self.stamp, self.due, self.delivered] {
            line.push(',');
            push_f64(line, num, x);
        }
        for b in [self.dropped, self.duplicate, self.reordered] {
            line.push_str(if b { ",1" } else { ",0" });
        }
    }
}

/// Decimal digits of `v` in `buf`.
pub(crate) fn itoa_u64(mut v: u64, buf: &mut [u8; 20]) -> &str {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    // only ASCII digits were written
    std::str::from_utf8(&buf[i..]).expect("ascii digits")
}
