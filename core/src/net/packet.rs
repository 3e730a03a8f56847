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
        format!(
            "{},{},{},{},{},{},{}",
            self.seq,
            self.stamp,
            self.due,
            self.delivered,
            self.dropped as u8,
            self.duplicate as u8,
            self.reordered as u8
        )
    }
}
