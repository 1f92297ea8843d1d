//! Where tract's time goes in one model of an artifact: every node of the optimised plan
//! timed over several runs, summed per op kind and listed per node.
//!
//! ```text
//! cargo run --release -p monolift-runtime --example tract_profile -- ARTIFACT [ROLE] [RUNS] [THREADS]
//! ```
//! ROLE is `full`, `encoder` (default) or `temporal`; inputs are seeded random frames and
//! the artifact's first instruction (or N(0,1) tensors for float inputs).

use std::collections::HashMap;
use std::path::PathBuf;

use monolift_artifact::Artifact;
use monolift_runtime::backend::tract::TractBackend;
use monolift_runtime::backend::{concrete_shape, Backend, BackendOptions};
use monolift_runtime::tensor::{DType, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(
        args.first()
            .ok_or_else(|| anyhow::anyhow!("usage: tract_profile ARTIFACT [ROLE] [RUNS] [THREADS]"))?,
    );
    let role = args.get(1).map(String::as_str).unwrap_or("encoder");
    let runs: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let threads: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let art = Artifact::load(&dir)?;
    // the graphs tract runs: an int8 artifact's own, not its float32 reference
    let models = art.manifest.models_for("tract").map_err(|e| anyhow::anyhow!(e))?;
    let (_, spec) = models
        .all()
        .into_iter()
        .find(|(r, _)| *r == role)
        .ok_or_else(|| anyhow::anyhow!("{}: no '{role}' model", dir.display()))?;
    let symbols: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), art.manifest.history)]
        .into_iter()
        .collect();
    let mut be = TractBackend::load(
        &art.path_of(spec),
        spec,
        &symbols,
        &BackendOptions::with_threads(threads),
    )?;
    let mut seed = 0x9e3779b97f4a7c15u64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let inputs: Vec<Tensor> = spec
        .inputs
        .iter()
        .map(|i| {
            let shape = concrete_shape(&i.shape, &symbols)?;
            let n: usize = shape.iter().product();
            Ok(match i.dtype {
                DType::Uint8 => Tensor::u8(shape, (0..n).map(|_| next() as u8).collect()),
                _ => Tensor::f32(
                    shape,
                    (0..n)
                        .map(|_| (next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0)
                        .collect(),
                ),
            })
        })
        .collect::<anyhow::Result<_>>()?;
    // Plain runs first: the node sum below leaves out what a run spends between nodes.
    let mut wall: Vec<f64> = (0..runs)
        .map(|_| {
            let t0 = std::time::Instant::now();
            be.run(inputs.clone()).map(|_| t0.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_, _>>()?;
    wall.sort_by(f64::total_cmp);
    let nodes = be.profile(inputs, runs)?;
    let total: u128 = nodes.iter().map(|n| n.nanos).sum();
    let ms = |ns: u128| ns as f64 / runs as f64 / 1e6;
    println!(
        "{role}: {} nodes, {:.2} ms per run summed over nodes, plain run median {:.2} ms ({runs} runs, {threads} thread(s))",
        nodes.len(),
        ms(total),
        wall[wall.len() / 2]
    );
    let mut by_op: HashMap<&str, (u128, usize)> = HashMap::new();
    for n in &nodes {
        let e = by_op.entry(n.op.as_str()).or_default();
        e.0 += n.nanos;
        e.1 += 1;
    }
    let mut ops: Vec<_> = by_op.into_iter().collect();
    ops.sort_by_key(|o| std::cmp::Reverse(o.1 .0));
    println!("\n{:<28} {:>6} {:>9} {:>6}", "op", "nodes", "ms/run", "share");
    for (op, (ns, count)) in &ops {
        println!(
            "{op:<28} {count:>6} {:>9.3} {:>5.1}%",
            ms(*ns),
            100.0 * *ns as f64 / total as f64
        );
    }
    let mut top: Vec<_> = nodes.iter().collect();
    top.sort_by_key(|n| std::cmp::Reverse(n.nanos));
    println!("\n{:<6} {:<24} {:>9} {:>6}  name", "node", "op", "ms/run", "share");
    for n in top.iter().take(25) {
        println!(
            "{:<6} {:<24} {:>9.3} {:>5.1}%  {}",
            n.id,
            n.op,
            ms(n.nanos),
            100.0 * n.nanos as f64 / total as f64,
            n.name
        );
        for line in &n.info {
            println!("{:>41}  {line}", "");
        }
    }
    Ok(())
}
